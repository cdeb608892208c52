// A dependency-free SVG line chart (loss curves, force traces, empirical CDFs).
export interface Series {
  name: string;
  points: [number, number][];
  color: string;
}

export function LineChart({
  series,
  width = 480,
  height = 200,
  xLabel,
  yLabel,
  logY = false,
}: {
  series: Series[];
  width?: number;
  height?: number;
  xLabel?: string;
  yLabel?: string;
  logY?: boolean;
}) {
  const tf = (y: number) => (logY ? Math.log10(Math.max(y, 1e-12)) : y);
  const all = series.flatMap((s) => s.points);
  if (all.length === 0) return <div className="muted">no data yet</div>;
  const xs = all.map((p) => p[0]);
  const ys = all.map((p) => tf(p[1]));
  const [x0, x1] = [Math.min(...xs), Math.max(...xs)];
  const [y0, y1] = [Math.min(...ys), Math.max(...ys)];
  const pad = 32;
  const sx = (x: number) => pad + ((x - x0) / (x1 - x0 || 1)) * (width - 2 * pad);
  const sy = (y: number) => height - pad - ((tf(y) - y0) / (y1 - y0 || 1)) * (height - 2 * pad);
  const fmt = (v: number) => (Math.abs(v) >= 100 ? v.toFixed(0) : v.toPrecision(3));
  return (
    <svg width={width} height={height} className="chart" role="img" aria-label={yLabel ?? "chart"}>
      <rect x={pad} y={pad} width={width - 2 * pad} height={height - 2 * pad} fill="none" stroke="#ccc" />
      {series.map((s) => (
        <polyline
          key={s.name}
          fill="none"
          stroke={s.color}
          strokeWidth={1.5}
          points={s.points.map((p) => `${sx(p[0])},${sy(p[1])}`).join(" ")}
        />
      ))}
      <text x={pad} y={height - 8} fontSize={10}>{fmt(x0)}</text>
      <text x={width - pad} y={height - 8} fontSize={10} textAnchor="end">{fmt(x1)}</text>
      <text x={4} y={pad} fontSize={10}>{fmt(logY ? 10 ** y1 : y1)}</text>
      <text x={4} y={height - pad} fontSize={10}>{fmt(logY ? 10 ** y0 : y0)}</text>
      {xLabel && <text x={width / 2} y={height - 8} fontSize={11} textAnchor="middle">{xLabel}</text>}
      {yLabel && <text x={width / 2} y={14} fontSize={11} textAnchor="middle">{yLabel}</text>}
      {series.map((s, i) => (
        <text key={s.name} x={width - pad} y={pad + 12 + 12 * i} fontSize={10} fill={s.color} textAnchor="end">
          {s.name}
        </text>
      ))}
    </svg>
  );
}

// Empirical CDF points of a sample.
export function ecdf(values: number[]): [number, number][] {
  const v = [...values].sort((a, b) => a - b);
  return v.map((x, i) => [x, (i + 1) / v.length]);
}
