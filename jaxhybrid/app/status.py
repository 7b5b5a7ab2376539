"""``jaxhybrid status RUN_DIR``: what a sweep's run folder holds, read without touching the run
(no lock, no write): the draws on disk, the chunks claimed by which worker and for how long,
the leases that ended, whether the run was finished, and an estimate of the time left from the
chunk files' times (issue 34)."""
from __future__ import annotations

import json
import time
from pathlib import Path

from ..errors import RunError
from ..sweep.claims import ClaimStore
from ..sweep.store import ChunkStore
from . import config as config_mod
from . import run_folder


def read(out_dir, now: float | None = None) -> dict:
    """The folder's state as a dict (what ``status --json`` prints)."""
    out = Path(out_dir)
    if run_folder.folder_kind(out) != "sweep" or not (out / "sweep.json").is_file():
        raise RunError(f"{out}: not a sweep's run folder (no sweep.json); status reads a sweep's folder",
                       field="RUN_DIR")
    now = time.time() if now is None else now
    rec = json.loads((out / "sweep.json").read_text())
    n = config_mod.load_toml(out / "config.toml")["sweep"]["draws"]
    store = ChunkStore(out, rec["fingerprint"])
    files = store.existing()
    done = sum(min(b, n) - a for a, b, _ in files if a < n)
    claims = ClaimStore(out, "status", 1.0)
    leases = claims.leases()
    on_disk = {f.name[:-4] for _, _, f in files}
    chunks = {t: x for t, x in leases.items() if t != "finish"}
    live = {t: x for t, x in chunks.items() if t not in on_disk and not x.done and x.live(now)}
    ended = {t: x for t, x in chunks.items() if t not in on_disk and not x.done and not x.live(now)}
    workers: dict[str, dict] = {}
    for x in claims.history():  # every generation: a chunk taken over counts for both workers
        if x.task == "finish":
            continue
        w = workers.setdefault(x.worker, {"host": x.host, "pid": x.pid, "chunks_claimed": 0, "holding": []})
        w["chunks_claimed"] += 1
        if x.task in live and live[x.task].generation == x.generation:
            w["holding"].append(x.task)
    times = sorted(f.stat().st_mtime for _, _, f in files)
    rate = None
    if len(times) >= 2 and times[-1] > times[0]:
        per_chunk = (sum(b - a for a, b, _ in files) / len(files))
        rate = (len(times) - 1) * per_chunk / (times[-1] - times[0])
    finish = leases.get("finish")
    return {"folder": str(out), "draws": n, "draws_done": done, "chunks_on_disk": len(files),
            "chunks_claimed_live": sorted(live), "chunks_lease_ended": sorted(ended),
            "workers": workers, "draws_per_s": rate,
            "eta_s": (n - done) / rate if rate and done < n else (0.0 if done >= n else None),
            "finished": bool(finish and finish.done) or (out / "summary.json").is_file() and done >= n,
            "finishing": bool(finish and not finish.done and finish.live(now)),
            "lease_s_left": {t: round(x.expires - now, 1) for t, x in live.items()}}


def format_status(s: dict) -> str:
    lines = [f"{s['folder']}: {s['draws_done']} of {s['draws']} draws on disk ({s['chunks_on_disk']} chunks)"
             + (", finished" if s["finished"] else ", being finished" if s["finishing"] else "")]
    if s["draws_per_s"]:
        lines.append(f"  {s['draws_per_s']:.3g} draws/s from the chunk files' times"
                     + (f", ~{s['eta_s']:.0f} s left" if s["eta_s"] else ""))
    for w, d in sorted(s["workers"].items()):
        hold = ", ".join(f"{t} ({s['lease_s_left'][t]:.0f} s of lease left)" for t in d["holding"]) or "nothing now"
        lines.append(f"  worker {w} (pid {d['pid']} on {d['host']}): {d['chunks_claimed']} chunks claimed; "
                     f"holds {hold}")
    if s["chunks_lease_ended"]:
        lines.append(f"  leases ended (the next worker takes them over): {', '.join(s['chunks_lease_ended'])}")
    return "\n".join(lines)
