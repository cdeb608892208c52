import { useState } from "react";
import { DEFAULT_VISER_PORT, viserUrlFor, type LiveInfo } from "../api/client";

const PORT_KEY = "farm_viser_port";

// The viser live view (3D rig, wrist and tactile images, force channels, force/width plot, hand control)
// embedded. Its address comes from the server (GET /api/v1/live) or, without that endpoint, the default
// port; a port typed here overrides both (kept in this browser).
// The viser URL to embed: a port typed on the live page (kept in this browser), else the server's answer.
export function resolveViserUrl(live: { info: LiveInfo } | null): string | null {
  const override = window.localStorage.getItem(PORT_KEY) ?? "";
  if (/^\d+$/.test(override)) return viserUrlFor({ url: null, port: Number(override) });
  return live ? viserUrlFor(live.info) : null;
}

export function LivePage({ live, error }: { live: { info: LiveInfo; source: "api" | "default" } | null; error: string | null }) {
  const [override, setOverride] = useState<string>(window.localStorage.getItem(PORT_KEY) ?? "");
  const [draft, setDraft] = useState<string>(override);
  const overridePort = /^\d+$/.test(override) ? Number(override) : null;
  const url =
    overridePort !== null
      ? viserUrlFor({ url: null, port: overridePort })
      : live
        ? viserUrlFor(live.info)
        : null;
  const apply = (value: string) => {
    const v = value.trim();
    if (v && !/^\d+$/.test(v)) return;
    if (v) window.localStorage.setItem(PORT_KEY, v);
    else window.localStorage.removeItem(PORT_KEY);
    setOverride(v);
  };
  const where =
    overridePort !== null
      ? `port ${overridePort} set in this browser`
      : live?.source === "api"
        ? "reported by the server"
        : `the default port ${DEFAULT_VISER_PORT} (this server does not report where its live view runs)`;
  return (
    <section>
      <h2>Live view</h2>
      {error && <p className="error" data-testid="live-error">cannot ask the server where the live view runs: {error}</p>}
      <p className="muted" data-testid="live-source">
        {url ? (
          <>
            Served by viser at <a href={url} target="_blank" rel="noreferrer">{url}</a> ({where}). To record by hand:
            start an episode with operator “by hand” on the Record page, then switch on hand control here. Click
            outside the view before using the keys (→ save, ← discard and redo, Esc stop).
          </>
        ) : live ? (
          "The server runs no live view (it failed to start or is switched off; the server log says why)."
        ) : (
          "asking the server where the live view runs…"
        )}
      </p>
      <div className="row">
        <label>
          viser port{" "}
          <input data-testid="viser-port" size={6} value={draft} placeholder="auto" onChange={(e) => setDraft(e.target.value)} />
        </label>
        <button data-testid="viser-port-apply" onClick={() => apply(draft)}>Use</button>
        {override && <button onClick={() => { setDraft(""); apply(""); }}>Automatic</button>}
      </div>
      {url && <iframe title="viser live view" data-testid="viser-frame" src={url} className="viser" />}
    </section>
  );
}
