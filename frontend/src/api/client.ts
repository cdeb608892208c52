// Typed REST client generated from the backend's OpenAPI schema (src/api/schema.d.ts, `npm run gen-api`).
import createClient, { type Middleware } from "openapi-fetch";
import type { components, paths } from "./schema";

export type Schemas = components["schemas"];
export type RigStatus = Schemas["RigStatus"];
export type Session = Schemas["SessionOut"];
export type Episode = Schemas["EpisodeOut"];
export type Dataset = Schemas["DatasetOut"];
export type Job = Schemas["JobOut"];
export type Checkpoint = Schemas["CheckpointOut"];
export type Run = Schemas["RunOut"];
export type Rollout = Schemas["RolloutOut"];
export type RunMetrics = Schemas["RunMetricsOut"];
export type Task = Schemas["TaskOut"];
// the simulated tasks' names (the backend's sim.tasks.registry) and the policies a run can deploy
export type TaskName = Schemas["SessionIn"]["task"];
export type PolicyName = NonNullable<Schemas["RunIn"]["policy"]>;

const TOKEN_KEY = "farm_token";

export function storedToken(): string | null {
  return window.localStorage.getItem(TOKEN_KEY);
}

export function storeToken(token: string | null): void {
  if (token) window.localStorage.setItem(TOKEN_KEY, token);
  else window.localStorage.removeItem(TOKEN_KEY);
}

// The login URL sets an HttpOnly cookie; a token pasted into the login form is sent as a bearer header.
const auth: Middleware = {
  async onRequest({ request }) {
    const token = storedToken();
    if (token) request.headers.set("Authorization", `Bearer ${token}`);
    return request;
  },
};

export const api = createClient<paths>({ baseUrl: "", credentials: "same-origin" });
api.use(auth);

export class ApiError extends Error {
  constructor(
    public status: number,
    message: string,
  ) {
    super(message);
  }
}

// A readable message for an error body: FastAPI's {"detail": "..."} or its validation list
// {"detail": [{"loc": [...], "msg": "..."}]}.
export function errorMessage(status: number, body: unknown, statusText: string): string {
  const detail = (body as { detail?: unknown } | undefined)?.detail;
  if (typeof detail === "string") return detail;
  if (Array.isArray(detail)) {
    return detail
      .map((d) => {
        const e = d as { loc?: unknown[]; msg?: string };
        const where = (e.loc ?? []).filter((x) => x !== "body").join(".");
        return where ? `${where}: ${e.msg ?? "invalid"}` : (e.msg ?? "invalid");
      })
      .join("; ");
  }
  if (status === 401) return "not logged in (or the token expired): open the login URL that `farm serve` printed";
  if (status === 403) return "this token may not do that";
  if (status === 404) return "not found (it may have been deleted)";
  if (status >= 500) return `the server failed (${status} ${statusText}); its log says why`;
  return `${status} ${statusText}`;
}

// Unwraps an openapi-fetch result: the data, or an ApiError carrying the server's message.
export async function call<T>(
  promise: Promise<{ data?: T; error?: unknown; response: Response }>,
): Promise<T> {
  let result: { data?: T; error?: unknown; response: Response };
  try {
    result = await promise;
  } catch (e) {
    throw new ApiError(0, `cannot reach the FARM Lab server (${e instanceof Error ? e.message : String(e)})`);
  }
  const { data, error, response } = result;
  if (error !== undefined || !response.ok) {
    throw new ApiError(response.status, errorMessage(response.status, error, response.statusText));
  }
  return data as T;
}

// ---- the viser live view's address ---------------------------------------------------------------
// GET /api/v1/live -> {running, port} (and optionally a full url). A server without the endpoint (404) is
// assumed to run the view on DEFAULT_VISER_PORT of this host, as `farm serve` starts it by default.
export interface LiveInfo {
  port: number | null;
  url?: string | null;
  running?: boolean;
}
export const DEFAULT_VISER_PORT = 8080;
type LivePath = "/api/v1/live";
type JsonOf<P> = P extends { get: { responses: { 200: { content: { "application/json": infer T } } } } } ? T : never;
// never while the schema lacks the path, else the endpoint's response type
type LiveFromSchema = JsonOf<paths[LivePath & keyof paths]>;
// compile-time check: when the schema has the endpoint, its response must be a LiveInfo
type LiveSchemaMatches = [LiveFromSchema] extends [never] ? true : LiveFromSchema extends LiveInfo ? true : false;
const liveSchemaMatches: LiveSchemaMatches = true;
void liveSchemaMatches;

function isLiveInfo(v: unknown): v is LiveInfo {
  const o = v as { url?: unknown; port?: unknown; running?: unknown } | null;
  return (
    typeof o === "object" && o !== null &&
    (o.port === null || typeof o.port === "number") &&
    (o.url === undefined || o.url === null || typeof o.url === "string") &&
    (o.running === undefined || typeof o.running === "boolean")
  );
}

const LOOPBACK = new Set(["127.0.0.1", "localhost", "::1", "[::1]", "0.0.0.0"]);

// Where the browser finds the viser view: the backend's URL when the browser can reach that host, else the
// backend's port on the host this page came from.
export function viserUrlFor(info: LiveInfo, page: Location = window.location): string | null {
  if (info.running === false) return null;
  if (info.url) {
    try {
      const u = new URL(info.url, page.href);
      if (!LOOPBACK.has(u.hostname) || LOOPBACK.has(page.hostname)) return u.toString();
      return `${page.protocol}//${page.hostname}:${u.port || info.port || DEFAULT_VISER_PORT}/`;
    } catch {
      // not a URL: fall through to the port
    }
  }
  if (info.port !== null) return `${page.protocol}//${page.hostname}:${info.port}/`;
  return null;
}

// The live view's address: {source: "api"} from GET /api/v1/live, or {source: "default"} without it.
export async function liveInfo(): Promise<{ info: LiveInfo; source: "api" | "default" }> {
  const fallback = { info: { port: DEFAULT_VISER_PORT }, source: "default" as const };
  const headers: Record<string, string> = {};
  const token = storedToken();
  if (token) headers.Authorization = `Bearer ${token}`;
  let response: Response;
  try {
    response = await fetch("/api/v1/live", { credentials: "same-origin", headers });
  } catch (e) {
    throw new ApiError(0, `cannot reach the FARM Lab server (${e instanceof Error ? e.message : String(e)})`);
  }
  if (response.status === 404) return fallback; // a server older than this dashboard
  const body: unknown = await response.json().catch(() => null);
  if (!response.ok) throw new ApiError(response.status, errorMessage(response.status, body, response.statusText));
  if (!isLiveInfo(body)) throw new ApiError(response.status, "GET /api/v1/live answered something that is not {running, port}");
  return { info: body, source: "api" };
}

// Server-sent events with the same credentials (EventSource sends cookies; the bearer goes as a query
// fallback is not supported, so a pasted token falls back to polling in the callers).
export function subscribe(path: string, onEvent: (event: string, data: string) => void): () => void {
  const source = new EventSource(path, { withCredentials: true });
  const handler = (e: MessageEvent) => onEvent((e as MessageEvent & { type: string }).type, e.data);
  for (const name of ["message", "progress", "log", "end", "state", "episode", "rollout", "estop"]) {
    source.addEventListener(name, handler as EventListener);
  }
  return () => source.close();
}
