import { defineConfig } from "vite";

// The station serves dist/ as static files; a relative base lets it mount them at any path.
// `npm run dev` proxies the API to a station on 127.0.0.1:8470 (LAYERSCAN_STATION overrides).
const station = process.env.LAYERSCAN_STATION ?? "http://127.0.0.1:8470";

export default defineConfig({
  base: "./",
  build: { outDir: "dist", emptyOutDir: true, sourcemap: true, chunkSizeWarningLimit: 1200 },
  server: { proxy: { "/api": { target: station, changeOrigin: false } } },
});
