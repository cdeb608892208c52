import { useEffect, useState } from "react";
import { api, call, subscribe, type Dataset, type Job } from "../api/client";
import { LineChart } from "../components/LineChart";
import { useAction, usePoll } from "../hooks";

// Training: start jobs, watch progress, the loss curve and logs, cancel.
export function TrainingPage() {
  const jobs = usePoll(() => call<Job[]>(api.GET("/api/v1/jobs", { params: { query: { kind: "train" } } })), 2_000);
  const datasets = usePoll(() => call<Dataset[]>(api.GET("/api/v1/datasets")), 5_000);
  const [datasetId, setDatasetId] = useState<number | null>(null);
  const [preset, setPreset] = useState<"smoke" | "paper">("smoke");
  const [steps, setSteps] = useState<string>("");
  const [selected, setSelected] = useState<number | null>(null);
  const act = useAction();
  return (
    <section>
      <h2>Training</h2>
      <div className="row">
        <select data-testid="train-dataset" value={datasetId ?? ""} onChange={(e) => setDatasetId(e.target.value ? Number(e.target.value) : null)}>
          <option value="">(dataset)</option>
          {(datasets.value ?? []).filter((d) => d.status === "ready").map((d) => (
            <option key={d.id} value={d.id}>#{d.id} {d.name} ({d.variant})</option>
          ))}
        </select>
        <select data-testid="train-preset" value={preset} onChange={(e) => setPreset(e.target.value as typeof preset)}>
          <option value="smoke">smoke</option>
          <option value="paper">paper</option>
        </select>
        <input data-testid="train-steps" placeholder="steps (preset default)" value={steps} onChange={(e) => setSteps(e.target.value)} />
        <button
          data-testid="train-start"
          onClick={() =>
            act.run(async () => {
              if (datasetId === null) throw new Error("choose a ready dataset");
              const text = steps.trim();
              // empty means the preset's default; anything else must be a whole number of steps
              if (text && !/^[1-9][0-9]*$/.test(text)) throw new Error(`steps must be a positive whole number, not "${text}"`);
              const job = await call(api.POST("/api/v1/jobs", { body: { dataset_id: datasetId, preset, steps: text ? Number(text) : null } }));
              setSelected(job.id);
              await jobs.reload();
            })
          }
        >
          Start training
        </button>
      </div>
      {act.error && <p className="error">{act.error}</p>}
      <table data-testid="jobs-table">
        <thead><tr><th>#</th><th>status</th><th>progress</th><th>loss</th><th /></tr></thead>
        <tbody>
          {(jobs.value ?? []).map((j) => (
            <tr key={j.id} className={j.id === selected ? "selected" : ""} onClick={() => setSelected(j.id)}>
              <td>{j.id}</td>
              <td data-testid={`job-status-${j.id}`}>{j.status}</td>
              <td>
                <progress data-testid={`job-progress-${j.id}`} max={1} value={j.progress} /> {(100 * j.progress).toFixed(0)}%
              </td>
              <td>{typeof j.metrics.loss === "number" ? j.metrics.loss.toExponential(2) : "-"}</td>
              <td>
                {(j.status === "queued" || j.status === "running") && (
                  <button data-testid={`job-cancel-${j.id}`} onClick={(e) => { e.stopPropagation(); void act.run(() => call(api.POST("/api/v1/jobs/{job_id}/cancel", { params: { path: { job_id: j.id } } }))); }}>
                    Cancel
                  </button>
                )}
              </td>
            </tr>
          ))}
        </tbody>
      </table>
      {jobs.error && <p className="error">jobs: {jobs.error}</p>}
      {selected !== null && (jobs.value ?? []).some((j) => j.id === selected) && (
        <JobDetail job={(jobs.value ?? []).find((j) => j.id === selected)!} />
      )}
    </section>
  );
}

function JobDetail({ job }: { job: Job }) {
  const jobId = job.id;
  const [lines, setLines] = useState<string[]>([]);
  const [loss, setLoss] = useState<Map<number, number>>(new Map());
  const [error, setError] = useState<string | null>(null);
  const addPoint = (m: Record<string, unknown> | undefined) => {
    if (m && typeof m.step === "number" && typeof m.loss === "number") {
      const step = m.step;
      const value = m.loss;
      setLoss((prev) => (prev.get(step) === value ? prev : new Map(prev).set(step, value)));
    }
  };
  useEffect(() => {
    setLines([]);
    setLoss(new Map());
    setError(null);
    call(api.GET("/api/v1/jobs/{job_id}/log", { params: { path: { job_id: jobId } } }))
      .then((log) => setLines(log.lines))
      .catch((e: unknown) => setError(e instanceof Error ? e.message : String(e)));
    return subscribe(`/api/v1/jobs/${jobId}/events`, (event, data) => {
      if (event === "log") setLines((prev) => [...prev.slice(-2000), data]);
      else if (event === "progress") {
        try {
          addPoint((JSON.parse(data) as { metrics?: Record<string, unknown> }).metrics);
        } catch {
          // not JSON: ignore
        }
      }
    });
  }, [jobId]);
  useEffect(() => addPoint(job.metrics), [job.metrics]);
  const points: [number, number][] = [...loss.entries()].sort((a, b) => a[0] - b[0]);
  return (
    <div className="detail" data-testid="job-detail">
      <h3>Job #{jobId} ({job.status})</h3>
      {job.error && <p className="error">{job.error}</p>}
      {error && <p className="error">log: {error}</p>}
      <LineChart series={[{ name: "loss", points, color: "#c0392b" }]} xLabel="step" yLabel="training loss" logY />
      <pre className="log" data-testid="job-log">{lines.slice(-200).join("\n")}</pre>
    </div>
  );
}
