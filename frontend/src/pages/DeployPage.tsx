import { useState } from "react";
import { api, call, type Checkpoint, type PolicyName, type Rollout, type Run, type Task, type TaskName } from "../api/client";
import { ecdf, LineChart } from "../components/LineChart";
import { useAction, usePoll } from "../hooks";

// Deployment: runs of a checkpoint (or the scripted expert) on a task, their rollouts with labels,
// the success rate with its 95 % Wilson interval, W1 and the force CDFs.
export function DeployPage() {
  const runs = usePoll(() => call<Run[]>(api.GET("/api/v1/deployment-runs")), 2_000);
  const checkpoints = usePoll(() => call<Checkpoint[]>(api.GET("/api/v1/checkpoints")), 5_000);
  const tasks = usePoll(() => call<Task[]>(api.GET("/api/v1/tasks")), 60_000);
  const [name, setName] = useState("run");
  const [task, setTask] = useState<TaskName>("grape");
  const [policy, setPolicy] = useState<PolicyName>("checkpoint");
  const [checkpointId, setCheckpointId] = useState<number | null>(null);
  const [n, setN] = useState(2);
  const [selected, setSelected] = useState<number | null>(null);
  const act = useAction();
  const runPath = (id: number) => ({ params: { path: { run_id: id } } });
  return (
    <section>
      <h2>Deployment</h2>
      <div className="row">
        <input data-testid="run-name" value={name} onChange={(e) => setName(e.target.value)} />
        <select data-testid="run-task" value={task} onChange={(e) => setTask(e.target.value as typeof task)}>
          {(tasks.value ?? []).map((t) => (
            <option key={t.id} value={t.name}>
              {t.name}
            </option>
          ))}
        </select>
        <select data-testid="run-policy" value={policy} onChange={(e) => setPolicy(e.target.value as typeof policy)}>
          <option value="checkpoint">checkpoint</option><option value="expert">scripted expert</option><option value="expert-binary">expert (binary gripper)</option>
        </select>
        {policy === "checkpoint" && (
          <select data-testid="run-checkpoint" value={checkpointId ?? ""} onChange={(e) => {
            const id = e.target.value ? Number(e.target.value) : null;
            setCheckpointId(id);
            // a checkpoint that knows its task (a shipped policy) selects it
            const known = (checkpoints.value ?? []).find((c) => c.id === id)?.task;
            if (known) setTask(known as TaskName);
          }}>
            <option value="">(checkpoint)</option>
            {(checkpoints.value ?? []).map((c) => <option key={c.id} value={c.id}>#{c.id} {c.name}</option>)}
          </select>
        )}
        <input data-testid="run-n" type="number" min={1} value={n} onChange={(e) => setN(Number(e.target.value))} />
        <button
          data-testid="run-create"
          onClick={() =>
            act.run(async () => {
              const run = await call(api.POST("/api/v1/deployment-runs", { body: { name, task, policy, checkpoint_id: checkpointId, n_rollouts: n, seed: 0 } }));
              setSelected(run.id);
              await runs.reload();
            })
          }
        >
          Create run
        </button>
      </div>
      {act.error && <p className="error">{act.error}</p>}
      <table data-testid="runs-table">
        <thead><tr><th>#</th><th>name</th><th>task</th><th>policy</th><th>status</th><th /></tr></thead>
        <tbody>
          {(runs.value ?? []).map((r) => (
            <tr key={r.id} className={r.id === selected ? "selected" : ""}>
              <td>{r.id}</td><td>{r.name}</td><td>{r.task}</td><td>{r.policy}</td>
              <td data-testid={`run-status-${r.id}`}>{r.status}</td>
              <td>
                <button data-testid={`run-open-${r.id}`} onClick={() => setSelected(r.id)}>Open</button>
                {r.status === "created" && <button data-testid={`run-start-${r.id}`} onClick={() => act.run(() => call(api.POST("/api/v1/deployment-runs/{run_id}/start", runPath(r.id))))}>Start</button>}
                {r.status === "running" && <button onClick={() => act.run(() => call(api.POST("/api/v1/deployment-runs/{run_id}/stop", runPath(r.id))))}>Stop</button>}
              </td>
            </tr>
          ))}
        </tbody>
      </table>
      {selected !== null && <RunDetail runId={selected} />}
    </section>
  );
}

function RunDetail({ runId }: { runId: number }) {
  const path = { params: { path: { run_id: runId } } };
  const rollouts = usePoll(() => call<Rollout[]>(api.GET("/api/v1/deployment-runs/{run_id}/rollouts", path)), 2_000, [runId]);
  const metrics = usePoll(() => call(api.GET("/api/v1/deployment-runs/{run_id}/metrics", path)), 2_000, [runId]);
  const act = useAction();
  const m = metrics.value;
  const label = (r: Rollout, outcome: "success" | "failure" | null) =>
    act.run(async () => {
      await call(api.PUT("/api/v1/rollouts/{rollout_id}/label", { params: { path: { rollout_id: r.id } }, body: { outcome } }));
      await rollouts.reload();
      await metrics.reload();
    });
  const colors = ["#2980b9", "#27ae60", "#8e44ad", "#d35400", "#16a085", "#c0392b"];
  return (
    <div className="detail" data-testid="run-detail">
      <h3>Run #{runId}</h3>
      {m && (
        <p data-testid="run-metrics">
          success {m.n_success}/{m.n_rollouts}
          {m.success_rate !== null && m.success_rate !== undefined && ` = ${(100 * m.success_rate).toFixed(0)} %`} (95 % CI{" "}
          {(100 * m.ci95[0]).toFixed(0)}–{(100 * m.ci95[1]).toFixed(0)} %) · W1 {m.w1_n !== null && m.w1_n !== undefined ? `${m.w1_n.toFixed(3)} N` : "-"}
        </p>
      )}
      {act.error && <p className="error">{act.error}</p>}
      <table>
        <thead><tr><th>rollout</th><th>automatic</th><th>label</th><th>failure</th><th>peak force</th><th /></tr></thead>
        <tbody>
          {(rollouts.value ?? []).map((r) => (
            <tr key={r.id}>
              <td>{r.index}</td><td>{r.outcome_auto ?? "-"}</td><td>{r.outcome_manual ?? "-"}</td><td>{r.failure ?? ""}</td>
              <td>{r.peak_force_n !== null && r.peak_force_n !== undefined ? `${r.peak_force_n.toFixed(2)} N` : "-"}</td>
              <td>
                <button onClick={() => label(r, "success")}>✓</button>
                <button onClick={() => label(r, "failure")}>✗</button>
              </td>
            </tr>
          ))}
        </tbody>
      </table>
      <LineChart
        xLabel="normal force (N)"
        yLabel="empirical CDF of the grip force"
        series={(rollouts.value ?? []).filter((r) => r.force_trace.length > 0).map((r, i) => ({
          name: `rollout ${r.index}`,
          points: ecdf(r.force_trace),
          color: colors[i % colors.length],
        }))}
      />
    </div>
  );
}
