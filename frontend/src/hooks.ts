import { useCallback, useEffect, useRef, useState } from "react";
import { ApiError } from "./api/client";

// Polls `load` every `periodMs` while mounted; returns the latest value, the last error (message and HTTP
// status, 0 when the server could not be reached) and a reload.
export function usePoll<T>(load: () => Promise<T>, periodMs: number, deps: unknown[] = []) {
  const [value, setValue] = useState<T | null>(null);
  const [error, setError] = useState<string | null>(null);
  const [errorStatus, setErrorStatus] = useState<number | null>(null);
  const loadRef = useRef(load);
  loadRef.current = load;
  const reload = useCallback(async () => {
    try {
      setValue(await loadRef.current());
      setError(null);
      setErrorStatus(null);
    } catch (e) {
      setError(e instanceof Error ? e.message : String(e));
      setErrorStatus(e instanceof ApiError ? e.status : 0);
    }
  }, []);
  useEffect(() => {
    void reload();
    const id = window.setInterval(() => void reload(), periodMs);
    return () => window.clearInterval(id);
    // eslint-disable-next-line react-hooks/exhaustive-deps
  }, [reload, periodMs, ...deps]);
  return { value, error, errorStatus, reload };
}

// Runs an action, remembering its error message for display.
export function useAction() {
  const [busy, setBusy] = useState(false);
  const [error, setError] = useState<string | null>(null);
  const run = useCallback(async (action: () => Promise<unknown>) => {
    setBusy(true);
    setError(null);
    try {
      await action();
    } catch (e) {
      setError(e instanceof Error ? e.message : String(e));
    } finally {
      setBusy(false);
    }
  }, []);
  return { busy, error, run };
}
