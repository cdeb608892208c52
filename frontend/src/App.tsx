import { useState } from "react";
import { api, call, liveInfo, storeToken, storedToken, type RigStatus } from "./api/client";
import { RigBar } from "./components/RigBar";
import { usePoll } from "./hooks";
import { DatasetsPage } from "./pages/DatasetsPage";
import { DeployPage } from "./pages/DeployPage";
import { EpisodesPage } from "./pages/EpisodesPage";
import { LivePage, resolveViserUrl } from "./pages/LivePage";
import { RecordPage } from "./pages/RecordPage";
import { TrainingPage } from "./pages/TrainingPage";

const PAGES = ["record", "episodes", "datasets", "training", "deployment", "live"] as const;
type Page = (typeof PAGES)[number];

export function App() {
  const status = usePoll(() => call<RigStatus>(api.GET("/api/v1/rig")), 500);
  const live = usePoll(liveInfo, 10_000);
  const [page, setPage] = useState<Page>("record");
  const [tokenInput, setTokenInput] = useState(storedToken() ?? "");
  const unauthorised = status.value === null && (status.errorStatus === 401 || status.errorStatus === 403);

  if (unauthorised) {
    return (
      <main className="login" data-testid="login">
        <h1>FARM Lab</h1>
        <p>Open the login URL that <code>farm serve</code> printed, or paste an API token (<code>farm token create</code>).</p>
        <input data-testid="token-input" value={tokenInput} onChange={(e) => setTokenInput(e.target.value)} placeholder="API token" />
        <button data-testid="token-submit" onClick={() => { storeToken(tokenInput.trim() || null); void status.reload(); }}>
          Log in
        </button>
        <p className="error">{status.error}</p>
      </main>
    );
  }
  return (
    <>
      <RigBar status={status.value} error={status.error} onChange={() => void status.reload()} />
      <nav>
        {PAGES.map((p) => (
          <button key={p} data-testid={`nav-${p}`} className={p === page ? "active" : ""} onClick={() => setPage(p)}>
            {p}
          </button>
        ))}
      </nav>
      <main>
        {page === "record" && <RecordPage status={status.value} refresh={() => void status.reload()} viserUrl={resolveViserUrl(live.value)} />}
        {page === "episodes" && <EpisodesPage />}
        {page === "datasets" && <DatasetsPage />}
        {page === "training" && <TrainingPage />}
        {page === "deployment" && <DeployPage />}
        {page === "live" && <LivePage live={live.value} error={live.error} />}
      </main>
    </>
  );
}
