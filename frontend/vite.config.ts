import { defineConfig } from "vite";
import react from "@vitejs/plugin-react";

// The backend serves dist/ at /; during `npm run dev` API calls are proxied to it.
export default defineConfig({
  plugins: [react()],
  base: "/",
  build: { outDir: "dist", sourcemap: false },
  server: { proxy: { "/api": "http://127.0.0.1:8000" } },
});
