import { useState } from "react";
import { api, call, type Episode } from "../api/client";
import { useAction, usePoll } from "../hooks";

// Episodes: label success/failure, notes, delete with confirmation and undo, download the MCAP.
export function EpisodesPage() {
  const episodes = usePoll(() => call<Episode[]>(api.GET("/api/v1/episodes")), 3_000);
  const act = useAction();
  const [undo, setUndo] = useState<Episode | null>(null);
  const path = (id: number) => ({ params: { path: { episode_id: id } } });
  const label = (e: Episode, success: boolean | null) =>
    act.run(async () => {
      await call(api.PUT("/api/v1/episodes/{episode_id}/label", { ...path(e.id), body: { success } }));
      await episodes.reload();
    });
  return (
    <section>
      <h2>Episodes</h2>
      {act.error && <p className="error">{act.error}</p>}
      {undo && (
        <p className="notice" data-testid="undo-bar">
          Episode #{undo.id} moved to the trash.{" "}
          <button
            data-testid="undo-delete"
            onClick={() =>
              act.run(async () => {
                await call(api.POST("/api/v1/episodes/{episode_id}/restore", path(undo.id)));
                setUndo(null);
                await episodes.reload();
              })
            }
          >
            Undo
          </button>
        </p>
      )}
      <table data-testid="episodes-table">
        <thead>
          <tr><th>#</th><th>session</th><th>status</th><th>duration</th><th>label</th><th>notes</th><th /></tr>
        </thead>
        <tbody>
          {(episodes.value ?? []).filter((e) => !e.deleted_at).map((e) => {
            // the server labels only episodes that were kept (saved, or incomplete after a crash)
            const kept = e.status === "saved" || e.status === "incomplete";
            const why = kept ? undefined : `a ${e.status} episode takes no label or notes`;
            return (
            <tr key={e.id} data-testid={`episode-${e.id}`}>
              <td>{e.id}</td>
              <td>{e.session_id}</td>
              <td>{e.status}</td>
              <td>{e.duration_s !== null && e.duration_s !== undefined ? `${e.duration_s.toFixed(1)} s` : "-"}</td>
              <td>
                <span data-testid={`label-${e.id}`}>{e.success === null || e.success === undefined ? "unlabelled" : e.success ? "success" : "failure"}</span>{" "}
                <button data-testid={`label-success-${e.id}`} disabled={!kept} title={why} onClick={() => label(e, true)}>✓</button>
                <button data-testid={`label-failure-${e.id}`} disabled={!kept} title={why} onClick={() => label(e, false)}>✗</button>
              </td>
              <td>
                <input
                  defaultValue={e.notes}
                  data-testid={`notes-${e.id}`}
                  disabled={!kept}
                  title={why}
                  onBlur={(ev) =>
                    act.run(() => call(api.PATCH("/api/v1/episodes/{episode_id}", { ...path(e.id), body: { notes: ev.target.value } })))
                  }
                />
              </td>
              <td>
                {e.path && <a href={`/api/v1/episodes/${e.id}/mcap`} download>MCAP</a>}{" "}
                <button
                  data-testid={`delete-${e.id}`}
                  onClick={() => {
                    if (!window.confirm(`Move episode #${e.id} to the trash?`)) return;
                    void act.run(async () => {
                      setUndo(await call(api.DELETE("/api/v1/episodes/{episode_id}", path(e.id))));
                      await episodes.reload();
                    });
                  }}
                >
                  Delete
                </button>
              </td>
            </tr>
            );
          })}
        </tbody>
      </table>
    </section>
  );
}
