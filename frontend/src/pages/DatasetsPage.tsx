import { useState } from "react";
import { api, call, type Dataset, type Session } from "../api/client";
import { useAction, usePoll } from "../hooks";

const VARIANTS = ["farm", "force-aware", "tactile-aware", "vision-only"] as const;

// Datasets: build one per policy variant from a session's episodes, and list them.
export function DatasetsPage() {
  const datasets = usePoll(() => call<Dataset[]>(api.GET("/api/v1/datasets")), 3_000);
  const sessions = usePoll(() => call<Session[]>(api.GET("/api/v1/sessions")), 10_000);
  const [name, setName] = useState("dataset");
  const [variant, setVariant] = useState<(typeof VARIANTS)[number]>("farm");
  const [sessionId, setSessionId] = useState<number | null>(null);
  const [onlySuccessful, setOnlySuccessful] = useState(false);
  const act = useAction();
  return (
    <section>
      <h2>Datasets</h2>
      <div className="row">
        <input data-testid="dataset-name" value={name} onChange={(e) => setName(e.target.value)} />
        <select data-testid="dataset-variant" value={variant} onChange={(e) => setVariant(e.target.value as typeof variant)}>
          {VARIANTS.map((v) => <option key={v}>{v}</option>)}
        </select>
        <select data-testid="dataset-session" value={sessionId ?? ""} onChange={(e) => setSessionId(e.target.value ? Number(e.target.value) : null)}>
          <option value="">(session)</option>
          {(sessions.value ?? []).map((s) => <option key={s.id} value={s.id}>#{s.id} {s.name}</option>)}
        </select>
        <label><input type="checkbox" checked={onlySuccessful} onChange={(e) => setOnlySuccessful(e.target.checked)} /> only successful</label>
        <button
          data-testid="dataset-build"
          onClick={() =>
            act.run(async () => {
              await call(api.POST("/api/v1/datasets", { body: { name, variant, session_id: sessionId, only_successful: onlySuccessful } }));
              await datasets.reload();
            })
          }
        >
          Build
        </button>
      </div>
      {act.error && <p className="error">{act.error}</p>}
      <table data-testid="datasets-table">
        <thead><tr><th>#</th><th>name</th><th>variant</th><th>status</th><th>episodes</th><th>steps</th><th>error</th></tr></thead>
        <tbody>
          {(datasets.value ?? []).map((d) => (
            <tr key={d.id}>
              <td>{d.id}</td><td>{d.name}</td><td>{d.variant}</td><td data-testid={`dataset-status-${d.id}`}>{d.status}</td>
              <td>{(d.episode_ids ?? []).length}</td><td>{String((d.statistics as Record<string, unknown>).n_steps ?? "-")}</td>
              <td className="error">{d.error ?? ""}</td>
            </tr>
          ))}
        </tbody>
      </table>
    </section>
  );
}
