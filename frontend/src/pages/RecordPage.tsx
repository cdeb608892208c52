import { useEffect, useState } from "react";
import { api, call, type Episode, type RigStatus, type Session, type Task, type TaskName } from "../api/client";
import { useAction, usePoll } from "../hooks";

// One stream of the recorder's live statistics (RigStatus.live_stats: {stream: {count, rate_hz, overflow}}).
type LiveStream = { count?: number; rate_hz?: number; overflow?: number; dropped?: number };

function isStream(v: unknown): v is LiveStream {
  return typeof v === "object" && v !== null && !Array.isArray(v) && ("count" in v || "rate_hz" in v);
}

const TYPING = new Set(["INPUT", "SELECT", "TEXTAREA"]);

// whether key presses reach this page's handler: document.hasFocus() is also true while a nested frame
// (the embedded live view) has the focus, and then the keys go to that frame
function pageHasKeys(): boolean {
  return document.hasFocus() && document.activeElement?.tagName !== "IFRAME";
}

// Recording: choose or create a session, then start/save/discard/stop episodes (keys: -> save,
// <- discard and redo, Esc stop), with live stream rates, dropped frames and the current force.
export function RecordPage({
  status,
  refresh,
  viserUrl,
}: {
  status: RigStatus | null;
  refresh: () => void;
  viserUrl: string | null;
}) {
  const tasks = usePoll(() => call<Task[]>(api.GET("/api/v1/tasks")), 60_000);
  const sessions = usePoll(() => call<Session[]>(api.GET("/api/v1/sessions")), 5_000);
  const [sessionId, setSessionId] = useState<number | null>(null);
  const [newName, setNewName] = useState("session");
  const [newTask, setNewTask] = useState<TaskName>("grape");
  const [operator, setOperator] = useState("expert");
  const [last, setLast] = useState<Episode | null>(null);
  const act = useAction();
  // the keys reach this page only while it has the focus: a click into the embedded live view (a
  // cross-origin frame) takes it, and the operator must see that before pressing a key that does nothing
  const [keysHere, setKeysHere] = useState<boolean>(pageHasKeys);
  const episodeId = status?.episode_id ?? null;
  const recording = status?.state === "recording";

  const start = () =>
    act.run(async () => {
      if (sessionId === null) throw new Error("choose or create a session first");
      setLast(await call(api.POST("/api/v1/episodes", { body: { session_id: sessionId, operator } })));
      refresh();
    });
  const finish = (action: "save" | "discard" | "stop", redo = false) =>
    act.run(async () => {
      if (episodeId === null) throw new Error("no episode is being recorded");
      const params = { params: { path: { episode_id: episodeId } } };
      const path = `/api/v1/episodes/{episode_id}/${action}` as const;
      setLast(await call(api.POST(path, params)));
      refresh();
      if (redo && sessionId !== null) {
        setLast(await call(api.POST("/api/v1/episodes", { body: { session_id: sessionId, operator } })));
        refresh();
      }
    });

  useEffect(() => {
    const onKey = (e: KeyboardEvent) => {
      const target = e.target as HTMLElement | null;
      if (target && (TYPING.has(target.tagName) || target.isContentEditable)) return;
      if (!recording || e.repeat || act.busy) return;
      if (e.key === "ArrowRight") void finish("save");
      else if (e.key === "ArrowLeft") void finish("discard", true);
      else if (e.key === "Escape") void finish("stop");
      else return;
      e.preventDefault();
    };
    window.addEventListener("keydown", onKey);
    return () => window.removeEventListener("keydown", onKey);
  });

  useEffect(() => {
    const sync = () => setKeysHere(pageHasKeys());
    const timer = window.setInterval(sync, 500); // a frame taking the focus fires no event on this page
    window.addEventListener("focus", sync);
    window.addEventListener("blur", sync);
    return () => {
      window.clearInterval(timer);
      window.removeEventListener("focus", sync);
      window.removeEventListener("blur", sync);
    };
  }, []);

  const live: Record<string, unknown> = status?.live_stats ?? {};
  const nested = live.streams;
  const streamSource: Record<string, unknown> =
    typeof nested === "object" && nested !== null && !Array.isArray(nested) ? (nested as Record<string, unknown>) : live;
  const streams = Object.entries(streamSource).filter((e): e is [string, LiveStream] => isStream(e[1]));
  const force = typeof live.force_z_n === "number" ? live.force_z_n : null;
  const result = status?.operator_result ?? null;

  return (
    <section>
      <h2>Recording</h2>
      <div className="row">
        <label>
          Session{" "}
          <select
            data-testid="session-select"
            value={sessionId ?? ""}
            onChange={(e) => setSessionId(e.target.value ? Number(e.target.value) : null)}
          >
            <option value="">(choose)</option>
            {(sessions.value ?? []).map((s) => (
              <option key={s.id} value={s.id}>
                #{s.id} {s.name}
              </option>
            ))}
          </select>
        </label>
        <span className="muted">or new:</span>
        <input data-testid="session-name" value={newName} onChange={(e) => setNewName(e.target.value)} />
        <select data-testid="session-task" value={newTask} onChange={(e) => setNewTask(e.target.value as typeof newTask)}>
          {(tasks.value ?? []).map((t) => (
            <option key={t.id} value={t.name}>
              {t.name}
            </option>
          ))}
        </select>
        <button
          data-testid="session-create"
          onClick={() =>
            act.run(async () => {
              const s = await call(api.POST("/api/v1/sessions", { body: { name: newName, task: newTask, operator, notes: "" } }));
              setSessionId(s.id);
              await sessions.reload();
            })
          }
        >
          Create session
        </button>
      </div>
      <div className="row">
        <label>
          Operator{" "}
          <select data-testid="operator" value={operator} onChange={(e) => setOperator(e.target.value)}>
            <option value="expert">scripted expert</option>
            <option value="human">by hand (hand control in the live view)</option>
          </select>
        </label>
        <button data-testid="episode-start" disabled={recording || act.busy} onClick={start}>
          Start episode
        </button>
        <button data-testid="episode-save" disabled={!recording || act.busy} onClick={() => finish("save")}>
          Save (→)
        </button>
        <button data-testid="episode-discard" disabled={!recording || act.busy} onClick={() => finish("discard", true)}>
          Discard and redo (←)
        </button>
        <button data-testid="episode-stop" disabled={!recording || act.busy} onClick={() => finish("stop")}>
          Stop (Esc)
        </button>
        <button
          data-testid="record-keys"
          className={keysHere ? "keys" : "keys keys-elsewhere"}
          title="the keys act on this page only while it has the focus"
          onClick={(e) => {
            e.currentTarget.focus();
            setKeysHere(pageHasKeys());
          }}
        >
          {keysHere ? "keys → ← Esc: active" : "keys go to the live view: click here to use → ← Esc"}
        </button>
      </div>
      {act.error && <p className="error" data-testid="record-error">{act.error}</p>}
      <p data-testid="record-status">
        {recording ? `recording episode #${episodeId}` : "not recording"}
        {status?.operator_running ? " — scripted expert demonstrating" : ""}
        {last ? ` · last: episode #${last.id} ${last.status}` : ""}
      </p>
      {operator === "human" && (
        <>
          <p className="muted" data-testid="record-hint">
            By hand: start the episode, switch on hand control in the view below, drag the gizmo (or nudge) and
            set the grip width and force; then click outside the view and save with → (← discards and redoes).
          </p>
          {viserUrl ? (
            <iframe title="viser live view" data-testid="record-viser-frame" src={viserUrl} className="viser" />
          ) : (
            <p className="error">the live view is not available (see the Live page)</p>
          )}
        </>
      )}
      {result && !status?.operator_running && (
        <p data-testid="operator-result">
          scripted expert: {result.finished ? "finished" : "stopped"}
          {typeof result.success === "boolean" ? (result.success ? ", task succeeded" : ", task failed") : ""}
          {typeof result.error === "string" ? ` — error: ${result.error}` : ""}
        </p>
      )}
      <p data-testid="record-force">
        current normal force: {force !== null ? `${force.toFixed(2)} N` : "not reported by the server (see the live view)"}
      </p>
      <table data-testid="record-streams">
        <thead>
          <tr><th>stream</th><th>samples</th><th>rate (Hz)</th><th>dropped</th></tr>
        </thead>
        <tbody>
          {streams.map(([name, st]) => (
            <tr key={name}>
              <td>{name}</td>
              <td>{st.count ?? "-"}</td>
              <td>{typeof st.rate_hz === "number" ? st.rate_hz.toFixed(1) : "-"}</td>
              <td>{st.overflow ?? st.dropped ?? "-"}</td>
            </tr>
          ))}
        </tbody>
      </table>
    </section>
  );
}
