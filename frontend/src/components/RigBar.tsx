import { api, call, type RigStatus } from "../api/client";
import { useAction } from "../hooks";

// Rig state with the emergency stop; rendered on every page, above everything else, even when the
// status cannot be read (the stop request is still sent).
export function RigBar({ status, error, onChange }: { status: RigStatus | null; error: string | null; onChange: () => void }) {
  const estop = useAction();
  const reset = useAction();
  const state = status?.state ?? "unavailable";
  return (
    <header className="rigbar" data-testid="rigbar">
      <strong>FARM Lab</strong>
      <span className={`state state-${state}`} data-testid="rig-state">
        {state}
      </span>
      <span>{status?.rig_name ?? "no rig"}{status?.is_sim ? " (simulated)" : ""}</span>
      {status?.message && <span className="muted">{status.message}</span>}
      {status && (
        <span className="devices" data-testid="rig-devices">
          {Object.entries(status.devices).map(([kind, d]) => (
            <span key={kind} className={d.connected ? "dev-ok" : "dev-off"} title={`${d.name}: ${d.samples} samples`}>
              {kind}
            </span>
          ))}
        </span>
      )}
      {error && <span className="error" data-testid="rig-error">status: {error}</span>}
      <span className="spacer" />
      {(state === "estopped" || state === "unavailable") && status !== null && (
        <button
          data-testid="rig-reset"
          onClick={() => reset.run(async () => { await call(api.POST("/api/v1/rig/reset")); onChange(); })}
          disabled={reset.busy}
          title={state === "estopped" ? "check the rig first" : "retry connecting the rig"}
        >
          {state === "estopped" ? "Reset e-stop" : "Reconnect rig"}
        </button>
      )}
      {reset.error && <span className="error">{reset.error}</span>}
      <button
        className="estop"
        data-testid="estop"
        onClick={() =>
          estop.run(async () => {
            await call(api.POST("/api/v1/rig/estop", { body: { reason: "dashboard emergency stop" } }));
            onChange();
          })
        }
      >
        EMERGENCY STOP
      </button>
      {estop.error && <span className="error" data-testid="estop-error">e-stop failed: {estop.error}</span>}
    </header>
  );
}
