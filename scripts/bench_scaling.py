#!/usr/bin/env python
"""Scaling benchmark: every stage's wall time and peak memory as the number of views N grows (issue 11, item 3).

For every N in --sizes (default 25 50 100 200 400) the built-in demo scene (`colmap_hartley.demo`: a
rendered textured room seen by N cameras on an arc, each with its own focal length, exact truth in
truth.json) is rendered once and cached under --cache (default OUT/scenes/N). On it both methods run,
each in a fresh child process with a fresh database (under --work, default /tmp), pinned to --threads
cores when the machine has more:

* ours   (ours-global, ours-incremental: with that mapper forced, `{"mapping": {"mapper": ...}}`)
         `pipeline.init(db, image_path=..., output=..., options=load_options(None, {"num_threads": T,
         "seed": S, "export": {"render": False}}), progress=False)`; the wall time of each stage is the
         report's `timings_s`, whatever stages the report holds (read generically); its `cpu_s` is
         kept too (the main process only: not the CPU of a pool's workers).
* plain  pycolmap with its defaults, as in scripts/bench_pipeline.py: `extract_features`,
         `match_exhaustive`, `incremental_mapping`; only num_threads and the random seeds are set.
         Its stages extract / match / map are timed around the calls.

Peak memory per stage: a thread of this (parent) process reads /proc/<pid>/status of the child and of
the child's own child processes (a process pool's workers) every --interval seconds (default 0.02);
from the parent, so that it never waits for the child's GIL. Stage boundaries are the "stage <name>"
INFO lines that `pipeline.Timings` logs, timestamped in the child by a logging handler as they are
emitted (CLOCK_MONOTONIC, which both processes share; for plain: marks around the calls); a stage
runs from its line to the next one (the last to the return of `init`). At each boundary the child
also reads the kernel's exact high-water mark VmHWM and resets it (writing 5 to /proc/self/clear_refs),
so that no transient peak of the child between two samples is lost. The peak of a stage is the larger
of the two: the high-water mark (exact, the child only) and the largest sampled memory of the
process tree: the child's RSS plus its workers' private resident memory (RssAnon + RssShmem; the
pages of the shared libraries they load are the child's too, and counted once; their whole RSS is
kept as "children_rss_mb"). The figures are the resident memory of the whole process, not increments:
the imports alone are 100-200 MB ("base_mb").

Accuracy: registered images of the largest model, and the focal error |f - f_true| / f_true against
truth.json of the registered images (`focal_final`: after mapping; for ours also `focal_init`).

Output, in --out (default out/bench_scaling):
  results.json   every run (incremental: a rerun skips the (N, method, repeat) already measured,
                 unless --force; failed runs are tried again, timed-out runs only with a longer --timeout)
  summary.md     the tables printed at the end: per N and method each stage's wall s / peak MB, the
                 total, registered images, focal error; ours / plain per N (and the per-pair stage's
                 share of matching, to be at most 0.25); the scaling exponent of each stage
  scaling.png    log-log: wall time per stage against N (left) and peak memory (right); ours solid,
                 plain dashed
  logs/          each child's stdout and stderr

Usage:
  python scripts/bench_scaling.py [--sizes 25 50 100 200 400] [--methods ours ours-global ours-incremental plain]
         [--repeat 1]
         [--threads 2] [--out out/bench_scaling] [--cache OUT/scenes] [--force] [--timeout SECONDS]
  python scripts/bench_scaling.py --summarize      # tables and plot of the results already measured
"""

from __future__ import annotations

import argparse
import json
import logging
import math
import os
import resource
import shutil
import signal
import statistics
import subprocess
import sys
import tempfile
import threading
import time
from datetime import UTC, datetime
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
SIZES = (25, 50, 100, 200, 400)
# ours: the defaults (mapping.mapper "auto"); ours-global, ours-incremental: that mapper forced
METHODS = ("ours", "ours-global", "ours-incremental", "plain")
RESULTS_VERSION = 1
# The per-pair stages of ours: robust F of the verified pairs ("pairs") and the lens and focal bootstrap
# over them ("calibrate"); issue 11 wants the per-pair work at most a quarter of the matching time. Both
# are shown: "pairs" alone and the two together.
PER_PAIR_STAGES, PER_PAIR_TARGET = ("pairs", "calibrate"), 0.25
SELECT_TARGET = 0.10  # issue 22: the model selection after mapping at most a tenth of mapping
# The order of the stages in the tables where the runs do not tell (they are merged with what the
# reports hold: a new stage takes its place after the stage it follows).
KNOWN_STAGES = ("prepare", "extract", "match", "read", "split", "pairs", "calibrate", "seed", "write", "map",
                "select", "export")
MB = 1024.0  # kB per MB (VmRSS is in kB)


# ------------------------------------------------------------------------------------------ the scenes


def scene_ok(root: Path, n: int, seed: int) -> bool:
    """Whether `root` holds a complete demo scene with `n` views rendered from `seed`."""
    try:
        truth = json.loads((root / "truth.json").read_text())
    except (OSError, ValueError):
        return False
    images = truth.get("images", {})
    return (truth.get("seed") == seed and len(images) == n
            and all((root / "images" / name).is_file() for name in images))


def ensure_scene(cache: Path, n: int, seed: int) -> tuple[Path, float | None]:
    """The cached scene of `n` views (rendered now if missing or incomplete) and the seconds the
    rendering took (None: it was cached). Rendered into a temporary folder, then renamed."""
    from colmap_hartley import demo

    root = cache / str(n)
    if scene_ok(root, n, seed):
        return root, None
    if root.exists():
        if not ((root / "truth.json").exists() or (root / "images").is_dir()):
            raise SystemExit(f"{root} exists and is not a demo scene: choose another --cache")
        shutil.rmtree(root)
    cache.mkdir(parents=True, exist_ok=True)
    tmp = Path(tempfile.mkdtemp(prefix=f".{n}-", dir=cache))
    print(f"rendering the demo scene with {n} views into {root} ...", flush=True)
    t0 = time.perf_counter()
    try:
        demo.make_demo_scene(tmp, seed=seed, num_images=n)
        tmp.rename(root)
    except BaseException:
        shutil.rmtree(tmp, ignore_errors=True)
        raise
    return root, round(time.perf_counter() - t0, 1)


def scene_info(root: Path) -> dict:
    """What the scene is: views, focal range, the arc's azimuth spacing (for the record)."""
    truth = json.loads((root / "truth.json").read_text())["images"]
    focals = [v["focal"] for v in truth.values()]
    # azimuth about the point the demo frames its views around, (0, 0.3, 0.7); the arc is on the -y side
    azimuths = sorted(math.degrees(math.atan2(v["center"][0], 0.3 - v["center"][1])) for v in truth.values())
    gaps = [b - a for a, b in zip(azimuths, azimuths[1:])]
    return {"num_images": len(truth), "focal_px": [round(min(focals)), round(max(focals))],
            "azimuth_deg": [round(azimuths[0], 1), round(azimuths[-1], 1)],
            "azimuth_gap_deg_median": round(statistics.median(gaps), 3) if gaps else None}


# ------------------------------------------------------------------------------------------ child side


def _status_kb(path: str, keys: tuple[str, ...]) -> dict[str, int]:
    """Fields of a /proc/<pid>/status in kB ({} when the process is gone)."""
    out = {}
    try:
        with open(path) as fh:
            for line in fh:
                key, _, value = line.partition(":")
                if key in keys:
                    out[key] = int(value.split()[0])
    except (OSError, ValueError, IndexError):
        return {}
    return out


def _descendants(pid: int) -> list[int]:
    """All child processes of `pid`, recursively (through /proc/<pid>/task/<tid>/children)."""
    out, todo = [], [pid]
    while todo:
        p = todo.pop()
        try:
            tasks = os.listdir(f"/proc/{p}/task")
        except OSError:
            continue
        for tid in tasks:
            try:
                with open(f"/proc/{p}/task/{tid}/children") as fh:
                    kids = [int(k) for k in fh.read().split()]
            except (OSError, ValueError):
                continue
            out += kids
            todo += kids
    return out


class StageMarks:
    """The stage boundaries of the child (monotonic clock, which the parent's sampler shares) and the
    exact high-water mark of the child's RSS over each stage, reset at each boundary (see the module)."""

    def __init__(self):
        self.marks: list[tuple[float, str]] = []
        self.hwm_kb: dict[str, int] = {}  # stage -> VmHWM over the stage (kB), the largest of its runs
        self.can_reset = True
        self._last: str | None = None
        self._reset_hwm()

    def _reset_hwm(self) -> None:
        if self.can_reset:
            try:
                with open("/proc/self/clear_refs", "w") as fh:
                    fh.write("5")
            except OSError:
                self.can_reset = False

    def _close(self) -> None:
        if self._last is not None and self.can_reset:
            hwm = _status_kb("/proc/self/status", ("VmHWM",)).get("VmHWM")
            if hwm is not None:
                self.hwm_kb[self._last] = max(hwm, self.hwm_kb.get(self._last, 0))

    def mark(self, stage: str) -> None:
        """`stage` begins now (the one before ends)."""
        self._close()
        self._reset_hwm()
        self.marks.append((time.monotonic(), stage))
        self._last = stage

    def stop(self) -> float:
        """The last stage ends now; returns the time."""
        end = time.monotonic()
        self._close()
        self._last = None
        return end


class RssSampler:
    """A thread of the parent sampling the RSS (kB) of the child process and the private resident
    memory of its own children (RssAnon + RssShmem: their shared libraries' pages are the child's too)
    every `interval` seconds, from /proc. Unlike a thread in the child it never waits for the child's
    GIL: in ours' select stage at N = 50 a pycolmap call holding it kept such a thread from sampling
    for 6.3 s (65 samples in 16.6 s), and it saw 569 MB where the high-water mark was 1018 MB."""

    def __init__(self, pid: int, interval: float):
        self.pid, self.interval = pid, interval
        # (monotonic s, child's RSS, its children's private RSS, its children's whole RSS)
        self.samples: list[tuple[float, int, int, int]] = []
        self.max_children = 0
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, name="bench-rss", daemon=True)

    def __enter__(self) -> RssSampler:
        self._thread.start()
        return self

    def __exit__(self, *exc) -> None:
        self._stop.set()
        self._thread.join()

    def _run(self) -> None:
        kids: list[int] = []
        tick = 0
        while not self._stop.is_set():
            own = _status_kb(f"/proc/{self.pid}/status", ("VmRSS",)).get("VmRSS")
            if own is not None:  # None: not started yet, or a zombie
                if tick % 10 == 0:  # a pool's workers come and go more slowly than the samples
                    kids = _descendants(self.pid)
                    self.max_children = max(self.max_children, len(kids))
                tick += 1
                status = [_status_kb(f"/proc/{k}/status", ("VmRSS", "RssAnon", "RssShmem")) for k in kids]
                private = sum(st.get("RssAnon", 0) + st.get("RssShmem", 0) for st in status)
                self.samples.append((time.monotonic(), own, private, sum(st.get("VmRSS", 0) for st in status)))
            self._stop.wait(self.interval)

    def peak_mb(self) -> float | None:
        return _mb(max((own + kids for _, own, kids, _ in self.samples), default=None))

    def stage_memory(self, windows: list, hwm_kb: dict[str, int]) -> dict[str, dict]:
        """Per stage: its peak (see the module) and the sampled figures, in MB, over its windows
        [name, start, end]; a stage run several times (once per scene) has several."""
        inside: dict[str, list[tuple[float, int, int, int]]] = {}
        for name, t0, t1 in windows:
            inside.setdefault(name, []).extend(s for s in self.samples if t0 <= s[0] <= t1)
        out = {}
        for name, samples in inside.items():
            tree = max((own + kids for _, own, kids, _ in samples), default=None)
            own = max((own for _, own, _, _ in samples), default=None)
            kids_rss = max((rss for *_, rss in samples), default=None)
            hwm = hwm_kb.get(name)
            peak = max((v for v in (tree, hwm) if v is not None), default=None)
            out[name] = {"peak_mb": _mb(peak), "hwm_mb": _mb(hwm), "sampled_tree_mb": _mb(tree),
                         "sampled_own_mb": _mb(own), "children_rss_mb": _mb(kids_rss), "samples": len(samples)}
        return out

    def summary(self) -> dict:
        """How the sampling went: the number of samples, the achieved interval, the child processes."""
        ts = [s[0] for s in self.samples]
        gaps = [b - a for a, b in zip(ts, ts[1:])]
        return {"samples": len(ts), "interval_s": self.interval,
                "gap_s_median": round(statistics.median(gaps), 4) if gaps else None,
                "gap_s_max": round(max(gaps), 4) if gaps else None, "max_child_processes": self.max_children}


def _mb(kb: int | None) -> float | None:
    return None if kb is None else round(kb / MB, 1)


class StageLog(logging.Handler):
    """Marks the monitor at each "stage <name>" line of colmap_hartley.pipeline, when it is emitted;
    keeps the other INFO lines of colmap_hartley (the first `keep`) for the record."""

    def __init__(self, monitor: StageMarks, keep: int = 200):
        super().__init__(logging.INFO)
        self.monitor, self.keep, self.lines = monitor, keep, []

    def emit(self, record: logging.LogRecord) -> None:
        msg = record.getMessage()
        if record.name == "colmap_hartley.pipeline" and msg.startswith("stage "):
            self.monitor.mark(msg.split(None, 1)[1].strip())
        elif len(self.lines) < self.keep:
            self.lines.append(f"{record.levelname} {record.name}: {msg}")


def _windows(marks: list[tuple[float, str]], end: float) -> list[tuple[str, float, float]]:
    """Stage windows from the marks: each from its mark to the next (the last to `end`)."""
    times = [t for t, _ in marks] + [end]
    return [(name, t, times[i + 1]) for i, (t, name) in enumerate(marks)]


def _windows_from_timings(timings: dict[str, float], start: float) -> list[tuple[str, float, float]]:
    """Fallback when no stage line was seen: the report's durations laid end to end from `start`."""
    out, t = [], start
    for name, dt in timings.items():
        if name != "total":
            out.append((name, t, t + dt))
            t += dt
    return out


def _db_stats(db: Path) -> dict:
    import sqlite3

    conn = sqlite3.connect(f"file:{db}?mode=ro", uri=True)
    try:
        kp = [r[0] for r in conn.execute("SELECT rows FROM keypoints")]
        matched = conn.execute("SELECT COUNT(*) FROM matches").fetchone()[0]
        verified = conn.execute("SELECT COUNT(*) FROM two_view_geometries WHERE rows > 0").fetchone()[0]
        cameras = conn.execute("SELECT COUNT(*) FROM cameras").fetchone()[0]
    finally:
        conn.close()
    return {"keypoints_mean": round(statistics.mean(kp)) if kp else 0, "matched_pairs": matched,
            "verified_pairs": verified, "cameras": cameras, "size_mb": round(db.stat().st_size / 2**20, 1)}


def _focal_errors(focals: dict[str, float], truth: dict[str, float]) -> dict:
    errs = [abs(f - truth[n]) / truth[n] for n, f in focals.items() if n in truth and f is not None]
    return {"median": statistics.median(errs) if errs else None, "max": max(errs) if errs else None,
            "n": len(errs)}


def run_ours(scene: Path, work: Path, threads: int, seed: int, marks: StageMarks, mapper: str | None = None) -> dict:
    from colmap_hartley import pipeline
    from colmap_hartley.options import load_options

    overrides = {"num_threads": threads, "seed": seed, "export": {"render": False}}
    if mapper:
        overrides["mapping"] = {"mapper": mapper}
    options = load_options(None, overrides)
    db = work / "database.db"
    handler = StageLog(marks)
    for name in ("colmap_hartley", "colmap_hartley.pipeline"):
        logging.getLogger(name).setLevel(logging.INFO)
    logging.getLogger("colmap_hartley").addHandler(handler)
    start = time.monotonic()
    try:
        rep = pipeline.init(db, image_path=scene / "images", output=work / "out", options=options, progress=False)
    finally:
        end = marks.stop()
        logging.getLogger("colmap_hartley").removeHandler(handler)
    timings = dict(rep.timings_s)
    windows = _windows(marks.marks, end) if marks.marks else _windows_from_timings(timings, start)
    images = rep.images  # a Report, or a CollectionReport when the images make several scenes
    models = rep.models if hasattr(rep, "models") else {
        (i, k): m for i, r in enumerate(getattr(rep, "scenes", [])) if r is not None for k, m in r.models.items()}
    return {"stages": list(dict.fromkeys(w[0] for w in windows)), "wall": timings, "cpu": dict(rep.cpu_s),
            "init_wall_s": round(end - start, 3), "windows": windows, "hwm_kb": marks.hwm_kb,
            "windows_from": "stage log lines" if marks.marks else "report durations (no stage lines seen)",
            "registered": rep.registered_images, "num_images": rep.num_images, "num_models": len(models),
            "report": type(rep).__name__,
            "focal_init": {n: v.focal_init for n, v in images.items() if v.focal_init is not None},
            "focal_final": {n: v.focal_final for n, v in images.items() if v.focal_final is not None},
            "db": _db_stats(db), "log": handler.lines}


def run_plain(scene: Path, work: Path, threads: int, seed: int, marks: StageMarks) -> dict:
    import pycolmap

    db, out = work / "database.db", work / "sparse"
    out.mkdir(parents=True)
    wall, cpu = {}, {}

    def timed(stage, call):
        marks.mark(stage)
        t0, c0 = time.perf_counter(), time.process_time()
        result = call()
        wall[stage], cpu[stage] = round(time.perf_counter() - t0, 3), round(time.process_time() - c0, 3)
        return result

    extraction = pycolmap.FeatureExtractionOptions()
    extraction.num_threads = threads
    extraction.use_gpu = False
    match_opts = pycolmap.FeatureMatchingOptions()
    match_opts.num_threads = threads
    match_opts.use_gpu = False
    verification = pycolmap.TwoViewGeometryOptions()
    verification.ransac.random_seed = seed
    mapper = pycolmap.IncrementalPipelineOptions()
    mapper.num_threads = mapper.mapper.num_threads = threads
    mapper.random_seed = mapper.mapper.random_seed = mapper.triangulation.random_seed = seed

    def match():
        pycolmap.set_random_seed(seed)
        pycolmap.match_exhaustive(str(db), matching_options=match_opts, verification_options=verification,
                                  device=pycolmap.Device.cpu)

    def reconstruct():
        pycolmap.set_random_seed(seed)
        return pycolmap.incremental_mapping(str(db), str(scene / "images"), str(out), mapper)

    start, c_start = time.monotonic(), time.process_time()
    try:
        timed("extract", lambda: pycolmap.extract_features(str(db), str(scene / "images"),
                                                           extraction_options=extraction, device=pycolmap.Device.cpu))
        timed("match", match)
        models = timed("map", reconstruct)
    finally:
        end = marks.stop()
    wall["total"], cpu["total"] = round(end - start, 3), round(time.process_time() - c_start, 3)
    windows = _windows(marks.marks, end)
    final, registered = {}, 0
    if models:
        best = max(models.values(), key=lambda r: r.num_reg_images())
        registered = best.num_reg_images()
        for im in best.images.values():
            if im.has_pose:
                cam = best.cameras[im.camera_id]
                idx = list(cam.focal_length_idxs())
                final[im.name] = float(sum(cam.params[i] for i in idx) / len(idx))
    return {"stages": [w[0] for w in windows], "wall": wall, "cpu": cpu, "init_wall_s": wall["total"],
            "windows": windows, "hwm_kb": marks.hwm_kb, "windows_from": "marks around the calls",
            "registered": registered, "num_images": len(list((scene / "images").iterdir())),
            "num_models": len(models), "focal_init": {}, "focal_final": final, "db": _db_stats(db), "log": []}


def child(args) -> None:
    if args.cpus:
        os.sched_setaffinity(0, [int(c) for c in args.cpus.split(",")])
    logging.basicConfig(level=logging.WARNING, format="%(levelname)s %(name)s: %(message)s")
    logging.getLogger().handlers[0].setLevel(logging.WARNING)  # the stage lines go to StageLog only
    import pycolmap

    pycolmap.logging.minloglevel = 2
    scene, work = Path(args.scene), Path(args.work)
    if args.method.startswith("ours"):
        from colmap_hartley import pipeline  # noqa: F401  imported before the clock, as plain's pycolmap
    base = _status_kb("/proc/self/status", ("VmRSS",)).get("VmRSS")
    marks = StageMarks()
    if args.method == "plain":
        res = run_plain(scene, work, args.threads, args.seed, marks)
    else:
        res = run_ours(scene, work, args.threads, args.seed, marks, mapper=args.method.partition("-")[2] or None)
    res["base_mb"] = _mb(base)
    res["hwm_reset"] = marks.can_reset
    truth = {n: v["focal"] for n, v in json.loads((scene / "truth.json").read_text())["images"].items()}
    res["focal_init_err"] = _focal_errors(res["focal_init"], truth)
    res["focal_final_err"] = _focal_errors(res["focal_final"], truth)
    res["pycolmap"] = pycolmap.__version__
    (work / "result.json").write_text(json.dumps(res))


# ----------------------------------------------------------------------------------------- parent side


def _loadavg() -> str:
    return " ".join(f"{x:.2f}" for x in os.getloadavg())


def _git() -> dict:
    def git(*a):
        p = subprocess.run(["git", "-C", str(REPO), *a], capture_output=True, text=True)
        return p.stdout.strip() if p.returncode == 0 else None

    dirty = git("status", "--porcelain", "--", "colmap_hartley")
    return {"commit": git("rev-parse", "--short", "HEAD"),
            "changed_files": None if dirty is None else len(dirty.splitlines())}


def load_results(path: Path) -> dict:
    if path.is_file():
        data = json.loads(path.read_text())
        if data.get("version") == RESULTS_VERSION:
            return data
        raise SystemExit(f"{path} has results of another version; move it away or choose another --out")
    return {"version": RESULTS_VERSION, "scenes": {}, "runs": []}


def save_results(path: Path, data: dict) -> None:
    tmp = path.with_name(path.name + ".tmp")
    tmp.write_text(json.dumps(data, indent=1))
    os.replace(tmp, path)


def _measured(rec: dict, timeout: float | None) -> bool:
    """Whether a stored run counts as measured: it succeeded, or it timed out at least as late."""
    if "error" not in rec:
        return True
    limit = rec.get("timeout_s")
    return limit is not None and timeout is not None and limit >= timeout


def _pin(threads: int, enabled: bool) -> list[int] | None:
    cpus = sorted(os.sched_getaffinity(0))
    return cpus[:threads] if enabled and len(cpus) > threads else None


def _kill(proc: subprocess.Popen) -> None:
    """Kill the child's own process group (the child was started in a session of its own, so this
    is the child and its pool's workers) and reap it."""
    try:
        os.killpg(proc.pid, signal.SIGKILL)
    except ProcessLookupError:
        pass
    proc.wait()


def run_one(scene: Path, n: int, method: str, repeat: int, args) -> dict:
    work_root = args.work
    work_root.mkdir(parents=True, exist_ok=True)
    work = Path(tempfile.mkdtemp(prefix=f"bench_scaling_{n}_{method}_", dir=work_root))
    logs = args.out / "logs"
    logs.mkdir(parents=True, exist_ok=True)
    cpus = _pin(args.threads, not args.no_pin)
    cmd = [sys.executable, str(Path(__file__).resolve()), "--child", "--scene", str(scene), "--method", method,
           "--work", str(work), "--threads", str(args.threads), "--seed", str(args.seed)]
    if cpus:
        cmd += ["--cpus", ",".join(map(str, cpus))]
    env = dict(os.environ)
    for var in ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS"):
        env[var] = str(args.threads)
    rec = {"n": n, "method": method, "repeat": repeat, "threads": args.threads, "seed": args.seed, "cpus": cpus,
           "started": datetime.now(UTC).isoformat(timespec="seconds"), "load_before": _loadavg(),
           "git": _git()}
    log_path = logs / f"{n}-{method}-{repeat}.log"
    t0, ru0 = time.perf_counter(), resource.getrusage(resource.RUSAGE_CHILDREN)
    with log_path.open("w") as log:
        proc = subprocess.Popen(cmd, env=env, stdout=log, stderr=subprocess.STDOUT, start_new_session=True)
        with RssSampler(proc.pid, args.interval) as sampler:
            try:
                code = proc.wait(timeout=args.timeout)
            except subprocess.TimeoutExpired:
                _kill(proc)
                code = None
            except BaseException:  # Ctrl-C: the child (and its workers) go too
                _kill(proc)
                shutil.rmtree(work, ignore_errors=True)
                raise
    rec["process_wall_s"] = round(time.perf_counter() - t0, 1)
    # CPU of the child and of the processes it reaped (a pool's workers: the report's cpu_s has only
    # the child's own), imports included
    ru1 = resource.getrusage(resource.RUSAGE_CHILDREN)
    rec["process_cpu_s"] = round(ru1.ru_utime + ru1.ru_stime - ru0.ru_utime - ru0.ru_stime, 1)
    rec["process_peak_mb"] = sampler.peak_mb()  # the whole life of the child, imports included
    rec["sampling"] = sampler.summary()
    rec["load_after"] = _loadavg()
    result = work / "result.json"
    if code is None:
        rec["error"], rec["timeout_s"] = f"timed out after {args.timeout:g} s", args.timeout
    elif code != 0 or not result.is_file():
        tail = log_path.read_text(errors="replace").strip().splitlines()[-15:]
        rec["error"] = f"exit status {code}: " + "\n".join(tail)
    else:
        rec.update(json.loads(result.read_text()))
        rec["memory"] = sampler.stage_memory(rec.pop("windows"), rec.pop("hwm_kb"))
    if args.keep:
        rec["work"] = str(work)
    else:
        shutil.rmtree(work, ignore_errors=True)
    return rec


# ------------------------------------------------------------------------------------------ the tables


def _med(values) -> float | None:
    values = [v for v in values if v is not None]
    return statistics.median(values) if values else None


def _s(v: float | None) -> str:
    if v is None:
        return "-"
    return f"{v:.2f}" if v < 10 else f"{v:.1f}" if v < 1000 else f"{v:.0f}"


def _mbs(v: float | None) -> str:
    return "-" if v is None else f"{v:.0f}"


def _pct(v: float | None) -> str:
    return "-" if v is None else f"{100 * v:.2f}"


def _ratio(a: float | None, b: float | None) -> str:
    return "-" if a is None or not b else f"{a / b:.2f}"


def stage_order(runs: list[dict]) -> list[str]:
    """The stages of all runs in one order: the known order, each new stage after the one it follows."""
    order = [s for s in KNOWN_STAGES if any(s in r["wall"] for r in runs)]
    for r in runs:
        prev = None
        for s in r["stages"]:
            if s not in order:
                order.insert(0 if prev is None else order.index(prev) + 1, s)
            prev = s
    return order


def _group(runs: list[dict]) -> dict[tuple[int, str], list[dict]]:
    groups: dict[tuple[int, str], list[dict]] = {}
    for r in sorted(runs, key=lambda r: (r["n"], METHODS.index(r["method"]) if r["method"] in METHODS else 9)):
        groups.setdefault((r["n"], r["method"]), []).append(r)
    return groups


def stage_figures(rs: list[dict], stage: str) -> tuple[float | None, float | None]:
    """Median over the repeats of a stage's wall seconds and peak MB."""
    return (_med(r["wall"].get(stage) for r in rs),
            _med(r["memory"].get(stage, {}).get("peak_mb") for r in rs))


def peak_of(r: dict) -> float | None:
    return max((m["peak_mb"] for m in r["memory"].values() if m["peak_mb"] is not None), default=None)


def summarize(data: dict, sizes: list[int], methods: list[str]) -> str:
    runs = [r for r in data["runs"] if r["n"] in sizes and r["method"] in methods]
    ok = [r for r in runs if "error" not in r]
    lines = []
    if not ok:
        lines.append("no successful run to summarize")
    stages = stage_order(ok)
    groups = _group(ok)
    if ok:
        nrep = max(len(v) for v in groups.values())
        loads = [float(r[k].split()[0]) for r in ok for k in ("load_before", "load_after")]
        lines.append(f"Per stage: wall s / peak RSS MB (median of {nrep} repeat(s); {ok[0]['threads']} threads; "
                     f"1-minute load average {min(loads):.1f}-{max(loads):.1f} around the runs). Focal error: "
                     "|f - f_true| / f_true of the registered images, after mapping. Cores used: CPU s / wall s of "
                     "the child process, its workers and imports included (well below the threads where other "
                     "programs took the cores: then the timings are not those of a quiet machine).\n")
        hdr = ["N", "method", *stages, "total s / peak MB", "cores used", "registered", "focal err % median / max"]
        lines.append("| " + " | ".join(hdr) + " |")
        lines.append("|" + "---|" * 2 + "---:|" * (len(hdr) - 2))
        for (n, method), rs in groups.items():
            row = [str(n), method]
            for s in stages:
                wall, peak = stage_figures(rs, s)
                row.append("" if wall is None and peak is None else f"{_s(wall)} / {_mbs(peak)}")
            row.append(f"{_s(_med(r['wall']['total'] for r in rs))} / {_mbs(_med(peak_of(r) for r in rs))}")
            row.append(_s(_med(r["process_cpu_s"] / r["process_wall_s"] for r in rs
                               if r.get("process_cpu_s") is not None and r["process_wall_s"] > 0)))
            regs = sorted({r["registered"] for r in rs})
            row.append("/".join(map(str, regs)) + f" of {rs[0]['num_images']}")
            row.append(f"{_pct(_med(r['focal_final_err']['median'] for r in rs))} / "
                       f"{_pct(_med(r['focal_final_err']['max'] for r in rs))}")
            lines.append("| " + " | ".join(row) + " |")

        # ours against plain, per N
        lines.append(f"\nOurs / plain per N (wall time, peak memory, the common stages), and ours' per-pair "
                     f"stages ({' + '.join(PER_PAIR_STAGES)}) against its matching (target <= {PER_PAIR_TARGET}):\n")
        common = [s for s in ("extract", "match", "map") if s in stages]
        hdr = ["N", "ours s", "plain s", "wall ours/plain", "ours MB", "plain MB", "peak ours/plain",
               *[f"{s} ours/plain" for s in common], f"ours {PER_PAIR_STAGES[0]}/match",
               f"ours ({' + '.join(PER_PAIR_STAGES)})/match", "ours select/map", "pairs matched ours / plain"]
        lines.append("| " + " | ".join(hdr) + " |")
        lines.append("|---|" + "---:|" * (len(hdr) - 1))
        for n in sorted({r["n"] for r in ok}):
            o, p = groups.get((n, "ours"), []), groups.get((n, "plain"), [])
            ot, pt = _med(r["wall"]["total"] for r in o), _med(r["wall"]["total"] for r in p)
            om, pm = _med(peak_of(r) for r in o), _med(peak_of(r) for r in p)
            row = [str(n), _s(ot), _s(pt), _ratio(ot, pt), _mbs(om), _mbs(pm), _ratio(om, pm)]
            row += [_ratio(stage_figures(o, s)[0], stage_figures(p, s)[0]) for s in common]
            match_s = stage_figures(o, "match")[0]
            walls = [stage_figures(o, s)[0] for s in PER_PAIR_STAGES]
            for part in (walls[0], None if None in walls else sum(walls)):
                share = _ratio(part, match_s)
                row.append(share + (" (over)" if share != "-" and float(share) > PER_PAIR_TARGET else ""))
            select_share = _ratio(stage_figures(o, "select")[0], stage_figures(o, "map")[0])
            row.append(select_share + (" (over)" if select_share != "-" and float(select_share) > SELECT_TARGET
                                       else ""))
            pairs = [_med(r["db"]["matched_pairs"] for r in g) for g in (o, p)]
            row.append(" / ".join("-" if v is None else f"{v:.0f}" for v in pairs))
            lines.append("| " + " | ".join(row) + " |")

        # how each stage grows: d log t / d log N between consecutive sizes
        ns = sorted({r["n"] for r in ok})
        if len(ns) > 1:
            lines.append("\nScaling exponent of the wall time, d log t / d log N between consecutive N "
                         "(2: quadratic; '-' where a stage is under 0.5 s):\n")
            steps = list(zip(ns, ns[1:]))
            hdr = ["method", "stage", *[f"{a}->{b}" for a, b in steps]]
            lines.append("| " + " | ".join(hdr) + " |")
            lines.append("|---|---|" + "---:|" * len(steps))
            for method in methods:
                for s in [*stages, "total"]:
                    cells = []
                    for a, b in steps:
                        ta = _med(r["wall"].get(s) for r in groups.get((a, method), []))
                        tb = _med(r["wall"].get(s) for r in groups.get((b, method), []))
                        ok_ab = ta is not None and tb is not None and min(ta, tb) >= 0.5
                        cells.append(f"{math.log(tb / ta) / math.log(b / a):.2f}" if ok_ab else "-")
                    if any(c != "-" for c in cells):
                        lines.append(f"| {method} | {s} | " + " | ".join(cells) + " |")
    for r in runs:
        if "error" in r:
            last = r["error"].strip().splitlines()[-1] if r["error"].strip() else "?"
            lines.append(f"\nFAILED N={r['n']} {r['method']} (repeat {r['repeat']}): {last}")
    return "\n".join(lines)


def plot(data: dict, sizes: list[int], methods: list[str], path: Path) -> bool:
    """Log-log: wall s per stage against N (left), peak MB per stage (right); ours solid, plain dashed."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    import matplotlib.ticker
    from matplotlib.lines import Line2D

    ok = [r for r in data["runs"] if "error" not in r and r["n"] in sizes and r["method"] in methods]
    if not ok:
        return False
    groups = _group(ok)
    stages = [*stage_order(ok), "total"]
    # distinct colours for the stages that take the most time (tab20's dark shades first)
    by_time = sorted(stages[:-1], key=lambda s: -max(r["wall"].get(s, 0.0) for r in ok))
    palette = [plt.cm.tab20(2 * i) for i in range(10)] + [plt.cm.tab20(2 * i + 1) for i in range(10)]
    colours = {s: palette[i % len(palette)] for i, s in enumerate(by_time)}
    colours["total"] = "black"
    styles = {"ours": ("-", "o"), "plain": ("--", "s")}
    fig, axes = plt.subplots(1, 2, figsize=(13, 5.6))
    for method in methods:
        ls, marker = styles.get(method, (":", "^"))
        for s in stages:
            for ax, k in zip(axes, (0, 1)):
                pts = []
                for (n, m), rs in groups.items():
                    if m != method:
                        continue
                    if s == "total":
                        v = _med(r["wall"]["total"] for r in rs) if k == 0 else _med(peak_of(r) for r in rs)
                    else:
                        v = stage_figures(rs, s)[k]
                    if v is not None and v > 0:
                        pts.append((n, v))
                if pts:
                    pts.sort()
                    ax.plot([p[0] for p in pts], [p[1] for p in pts], ls=ls, marker=marker, ms=4,
                            color=colours[s], lw=2.2 if s == "total" else 1.4)
    ns = sorted({r["n"] for r in ok})
    for ax, ylabel, title in zip(axes, ("wall time [s]", "peak RSS of the process [MB]"),
                                 ("wall time per stage", "peak memory per stage")):
        ax.set_xscale("log")
        ax.set_yscale("log")
        ax.set_xticks(ns, [str(n) for n in ns])
        ax.xaxis.set_minor_formatter(matplotlib.ticker.NullFormatter())
        ax.set_xlabel("views N")
        ax.set_ylabel(ylabel)
        ax.set_title(f"{title} ({ok[0]['threads']} threads)", fontsize=10)
        ax.grid(True, which="both", alpha=0.3)
    handles = [Line2D([], [], color=colours[s], lw=2) for s in stages]
    handles += [Line2D([], [], color="grey", ls=styles.get(m, (":", "^"))[0], marker=styles.get(m, (":", "^"))[1])
                for m in methods]
    labels = [*stages, *[f"{m} ({'colmap-hartley init' if m == 'ours' else 'plain pycolmap'})" for m in methods]]
    fig.tight_layout(rect=(0, 0.12, 1, 1))
    fig.legend(handles, labels, loc="lower center", ncol=min(8, len(labels)), fontsize=8, frameon=False)
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return True


def report(data: dict, args) -> None:
    text = summarize(data, args.sizes, args.methods)
    scenes = {n: data["scenes"][str(n)] for n in args.sizes if str(n) in data["scenes"]}
    if scenes:
        text += "\n\nScenes: " + "; ".join(
            f"N={n}: focal {s['focal_px'][0]}-{s['focal_px'][1]} px, azimuth {s['azimuth_deg'][0]} to "
            f"{s['azimuth_deg'][1]} deg (median gap {s['azimuth_gap_deg_median']})"
            + (f", rendered in {s['render_s']:.0f} s" if s.get("render_s") else "") for n, s in scenes.items())
    print(text)
    (args.out / "summary.md").write_text(text + "\n")
    png = args.out / "scaling.png"
    if plot(data, args.sizes, args.methods, png):
        print(f"\nwritten: {args.out / 'results.json'}, {args.out / 'summary.md'}, {png}")


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0],
                                 formatter_class=argparse.ArgumentDefaultsHelpFormatter)
    ap.add_argument("--sizes", nargs="+", type=int, default=list(SIZES), help="numbers of views N")
    ap.add_argument("--methods", nargs="+", choices=METHODS, default=list(METHODS))
    ap.add_argument("--repeat", type=int, default=1, help="runs per (N, method), interleaved")
    ap.add_argument("--threads", type=int, default=2, help="num_threads of both methods (and the cores pinned)")
    ap.add_argument("--seed", type=int, default=0, help="random seed of both methods")
    ap.add_argument("--scene-seed", type=int, default=0, help="seed of the demo scene")
    ap.add_argument("--out", type=Path, default=REPO / "out" / "bench_scaling")
    ap.add_argument("--cache", type=Path, help="scene cache (None: OUT/scenes)")
    ap.add_argument("--work", type=Path, default=Path(tempfile.gettempdir()),
                    help="where the runs' databases and models go (removed after each run)")
    ap.add_argument("--force", action="store_true", help="measure again what results.json holds")
    ap.add_argument("--timeout", type=float, help="seconds per run, a run over it is killed (None: no limit)")
    ap.add_argument("--interval", type=float, default=0.02, help="RSS sampling interval, seconds")
    ap.add_argument("--no-pin", action="store_true", help="do not pin the runs to --threads cores")
    ap.add_argument("--keep", action="store_true", help="keep each run's work folder (databases, models)")
    ap.add_argument("--summarize", action="store_true", help="only print the tables and draw the plot")
    # child mode (internal)
    ap.add_argument("--child", action="store_true", help=argparse.SUPPRESS)
    ap.add_argument("--scene", help=argparse.SUPPRESS)
    ap.add_argument("--method", help=argparse.SUPPRESS)
    ap.add_argument("--cpus", help=argparse.SUPPRESS)
    args = ap.parse_args()
    if args.child:
        child(args)
        return
    if args.threads < 1 or args.repeat < 1 or any(n < 2 for n in args.sizes):
        ap.error("--threads and --repeat must be >= 1, every size >= 2")
    args.sizes = sorted(set(args.sizes))
    args.methods = [m for m in METHODS if m in args.methods]
    args.out.mkdir(parents=True, exist_ok=True)
    cache = args.cache or args.out / "scenes"
    results = args.out / "results.json"
    data = load_results(results)
    if args.summarize:
        report(data, args)
        return
    print(f"uptime: {subprocess.run(['uptime'], capture_output=True, text=True).stdout.strip()}; "
          f"{os.cpu_count()} CPUs, runs pinned to {_pin(args.threads, not args.no_pin) or 'no CPUs in particular'}",
          flush=True)
    for rep in range(args.repeat):
        for n in args.sizes:
            todo = [m for m in args.methods if args.force or not any(
                (r["n"], r["method"], r["repeat"]) == (n, m, rep) and _measured(r, args.timeout) for r in data["runs"])]
            if not todo:
                continue
            scene, render_s = ensure_scene(cache, n, args.scene_seed)
            info = data["scenes"].get(str(n), {})
            info.update(scene_info(scene), path=str(scene))
            if render_s is not None:
                info["render_s"] = render_s
            data["scenes"][str(n)] = info
            save_results(results, data)
            # interleaved, the order alternating with the repeat and the size
            for method in todo if (rep + args.sizes.index(n)) % 2 == 0 else todo[::-1]:
                print(f"[{rep}] N={n} {method} ... (load {_loadavg()})", flush=True)
                rec = run_one(scene, n, method, rep, args)
                data["runs"] = [r for r in data["runs"]
                                if (r["n"], r["method"], r["repeat"]) != (n, method, rep)] + [rec]
                save_results(results, data)
                if "error" in rec:
                    print(f"[{rep}] N={n} {method}: FAILED {rec['error'][-400:]}", flush=True)
                else:
                    print(f"[{rep}] N={n} {method}: total {rec['wall']['total']:.1f} s, peak {peak_of(rec):.0f} MB, "
                          f"registered {rec['registered']}/{rec['num_images']}, focal_final err median "
                          f"{_pct(rec['focal_final_err']['median'])} %", flush=True)
    report(data, args)


if __name__ == "__main__":
    main()
