// A live bundle (`ppo-nerf train --view`): the manifest changes as training goes on. Polls it every 2 s and
// swaps in the new weights when their SHA-256 changes; three failed polls in a row mean the server, i.e.
// training, is gone.

import { fetchManifest } from "./loader.js";
import { ViewerError } from "./gl.js";

export const POLL_MS = 2000;

/** Polls while the bundle is live; onChange({ live, ended, step }) after each poll that changed something. */
export function pollLive(viewer, onChange) {
  const state = {
    failures: 0,          // polls that failed in a row
    failedSha: undefined, // SHA-256 of an export this GPU cannot show, not downloaded again (undefined, not null:
                          // a manifest without a checksum matches it and is never loaded)
    live: true,
    ended: false,
  };
  const poll = async () => {
    if (viewer.destroyed) return;
    let m = null;
    try {
      m = await fetchManifest(viewer.bundleUrl);
      state.failures = 0;
    } catch (e) {
      state.failures += 1;
      if (state.failures >= 3) {
        state.live = false;
        state.ended = true;
        onChange({ ...state, step: viewer.stats.step });
      }
    }
    const sha = m?.weights?.sha256;
    if (m && sha !== viewer.manifest.weights.sha256 && sha !== state.failedSha) {
      try {
        await viewer.replaceWeights(m);
      } catch (e) {
        // a half-written export is retried at the next poll; a bundle this GPU cannot show is not
        if (e instanceof ViewerError && !/SHA-256|bytes/.test(e.message)) state.failedSha = sha;
        console.warn(`live update skipped: ${e.message}`);
      }
    }
    if (m) {
      state.live = !!m.live;
      if (!m.live) state.ended = true;
      onChange({ ...state, step: viewer.stats.step });
    }
    if (state.live) setTimeout(poll, POLL_MS);
  };
  setTimeout(poll, POLL_MS);
}
