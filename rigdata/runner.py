"""``rigdata run``: every stage for many captures on Dask, resumable, then packing and a report.

One Dask task per capture runs its stage chain (validate -> sfm -> mvs -> confidence
-> rectify -> occlusion); each stage skips itself when its record matches (see
:mod:`rigdata.stages.common`), so a rerun recomputes nothing that had finished.
By default an embedded ``LocalCluster`` of process workers with one thread each
is started; ``scheduler="tcp://host:port"`` joins an existing cluster instead and
the code path is the same. A failing capture is reported and the others go on.
When every capture is through, the finished ones are packed (``OUT/shards``) and
``OUT/report.html`` / ``report.json`` are written.

Layout of OUT: ``work/<capture_id>/<stage>/``, ``shards/``, ``report.html``,
``report.json``, ``run.json`` (the last run's summary), ``.lock``.

Killed at any moment (even SIGKILL), a run leaves only complete stage folders and
hidden temporaries (``.<name>.tmp-<pid>``), which the next run removes; the lock is an
``flock`` that the kernel releases with the process.
"""

from __future__ import annotations

import fcntl
import logging
import os
import shutil
import time
from dataclasses import asdict, dataclass, field
from pathlib import Path

from rigdata.errors import InputError, RigdataError

__all__ = ["CaptureOutcome", "RunResult", "find_captures", "process_capture", "run", "RunLock"]

log = logging.getLogger(__name__)
CONNECT_TIMEOUT_S = 30  # how long to wait for an external scheduler


@dataclass
class CaptureOutcome:
    capture_id: str
    capture_dir: str
    work: str
    status: str  # "done" | "skipped" (everything was already done) | "failed"
    reason: str = ""
    seconds: float = 0.0
    stages: dict = field(default_factory=dict)  # stage -> "done" | "reused"


@dataclass
class RunResult:
    out: Path
    outcomes: list[CaptureOutcome]
    pack: object | None
    seconds: float
    report: Path | None = None

    @property
    def failed(self) -> list[CaptureOutcome]:
        return [o for o in self.outcomes if o.status == "failed"]

    def counts(self) -> dict[str, int]:
        c = {"done": 0, "skipped": 0, "failed": 0}
        for o in self.outcomes:
            c[o.status] += 1
        return c


class RunLock:
    """An exclusive ``flock`` on ``OUT/.lock``; a second run on the same OUT is refused."""

    def __init__(self, out: Path):
        self.path = Path(out) / ".lock"
        self.fd: int | None = None

    def __enter__(self) -> "RunLock":
        self.path.parent.mkdir(parents=True, exist_ok=True)
        fd = os.open(self.path, os.O_RDWR | os.O_CREAT, 0o644)
        try:
            fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except BlockingIOError:
            holder = os.pread(fd, 200, 0).decode(errors="replace").strip()
            os.close(fd)
            raise InputError(f"another rigdata run is using this output folder ({holder or 'unknown process'}); "
                             "wait for it to finish or stop it", self.path) from None
        os.ftruncate(fd, 0)
        os.pwrite(fd, f"pid {os.getpid()} since {time.strftime('%Y-%m-%d %H:%M:%S')}\n".encode(), 0)
        self.fd = fd
        return self

    def __exit__(self, *exc) -> None:
        if self.fd is not None:
            os.ftruncate(self.fd, 0)
            fcntl.flock(self.fd, fcntl.LOCK_UN)
            os.close(self.fd)
            self.fd = None


def find_captures(paths: list[str | Path]) -> list[Path]:
    """Capture directories among ``paths``: each is one (has capture.json) or holds them."""
    out: list[Path] = []
    for p in map(Path, paths):
        if (p / "capture.json").is_file():
            out.append(p)
        elif p.is_dir():
            subs = sorted(d for d in p.iterdir() if (d / "capture.json").is_file())
            if not subs:
                raise InputError("neither a capture directory (no capture.json) nor a folder of captures", p)
            out.extend(subs)
        else:
            raise InputError("not a directory", p)
    return out


def _clean_temporaries(root: Path) -> int:
    """Remove what killed runs left: ``.<name>.tmp-<pid>`` / ``.<name>.old-<pid>`` folders and files."""
    n = 0
    for pat in (".*.tmp-*", ".*.old-*", ".*.tmp.*"):
        for p in list(root.rglob(pat)):
            if p.is_dir():
                shutil.rmtree(p, ignore_errors=True)
            else:
                p.unlink(missing_ok=True)
            n += 1
    return n


def _limit_threads(n: int) -> None:
    """Cap the native thread pools of this (worker) process at ``n``."""
    import cv2

    cv2.setNumThreads(n)
    try:
        import numba

        numba.set_num_threads(max(1, min(n, numba.config.NUMBA_NUM_THREADS)))
    except Exception:  # pragma: no cover
        pass


def process_capture(pipeline: str | None, overrides: tuple[str, ...], capture_dir: str, work: str,
                    native_threads: int = 0) -> dict:
    """Every stage of one capture; never raises for bad input (returns a failed outcome)."""
    import traceback

    from rigdata import config
    from rigdata.io.capture import check_capture
    from rigdata.stages import build_gt, occlusion, rectify

    t0 = time.perf_counter()
    if native_threads:
        _limit_threads(native_threads)
    cid = Path(capture_dir).name
    out = CaptureOutcome(cid, str(capture_dir), str(work), "failed")
    try:
        cap, problems = check_capture(Path(capture_dir))
        problems = [p for p in problems if p.severity == "error"]
        if problems:
            raise InputError("invalid capture: " + "; ".join(str(p) for p in problems[:5])
                             + (f" (+{len(problems) - 5} more)" if len(problems) > 5 else ""))
        out.capture_id = cap.capture_id
        cfgs = config.build(pipeline, overrides)
        b = build_gt.run(cfgs, capture_dir, work, progress=False)
        r = rectify.run(cfgs["rectify"], work, capture_dir)
        o = occlusion.run(cfgs["occlusion"], work)
        out.stages = {"sfm": b.sfm.reused, "mvs": b.mvs.reused, "confidence": b.confidence.reused,
                      "rectified": r.reused, "occlusion": o.reused}
        out.stages = {k: "reused" if v else "done" for k, v in out.stages.items()}
        out.status = "skipped" if all(v == "reused" for v in out.stages.values()) else "done"
    except RigdataError as e:
        out.reason = str(e)
    except Exception as e:  # an internal error: say what, keep the others going
        out.reason = f"internal error: {type(e).__name__}: {e}"
        log.error("%s: %s", capture_dir, traceback.format_exc())
    out.seconds = time.perf_counter() - t0
    return asdict(out)


def _die_with_parent_plugin():
    from distributed.diagnostics.plugin import WorkerPlugin

    class _DieWithParent(WorkerPlugin):
        """Worker plugin (embedded cluster only): the worker dies with the process that started it,
        so a SIGKILLed run leaves no orphan writing into OUT."""

        name = "rigdata-die-with-parent"

        def setup(self, worker) -> None:  # pragma: no cover - runs in the worker process
            import ctypes
            import signal

            try:
                ctypes.CDLL("libc.so.6", use_errno=True).prctl(1, signal.SIGKILL)  # PR_SET_PDEATHSIG
            except OSError:
                pass
            if os.getppid() == 1:
                os._exit(1)

    return _DieWithParent()


def run(pipeline: str | Path | None, captures: list[str | Path], out: str | Path, workers: int | None = None,
        scheduler: str | None = None, overrides: tuple[str, ...] = (), native_threads: int = 0,
        progress: bool = True, pack: bool = True) -> RunResult:
    """Run every stage for ``captures`` into ``out``; see the module doc."""
    from dask.distributed import Client, LocalCluster, as_completed
    from distributed import KilledWorker
    from tqdm import tqdm

    from rigdata import config
    from rigdata.stages import pack as pack_stage

    t0 = time.perf_counter()
    if logging.getLogger().getEffectiveLevel() > logging.DEBUG:
        for name in ("distributed", "dask", "tornado", "bokeh"):  # Dask's chatter only at debug level
            logging.getLogger(name).setLevel(logging.ERROR)
    out = Path(out)
    caps = find_captures(captures)
    cfgs = config.build(pipeline, overrides)  # configuration errors before any work
    pipeline = str(Path(pipeline).resolve()) if pipeline else None
    with RunLock(out):
        n = _clean_temporaries(out)
        if n:
            log.info("run: removed %d temporaries left by an interrupted run", n)
        seen: dict[str, Path] = {}
        outcomes: list[CaptureOutcome] = []
        jobs = []
        for c in caps:
            name = c.name
            if name in seen:
                outcomes.append(CaptureOutcome(name, str(c), "", "failed", f"same capture folder name as {seen[name]}"))
                continue
            seen[name] = c
            jobs.append((c, out / "work" / name))
        cpu = os.cpu_count() or 1
        if scheduler:
            cluster = None
            try:
                client = Client(scheduler, timeout=CONNECT_TIMEOUT_S)
            except (OSError, TimeoutError) as e:
                raise InputError(f"cannot reach the Dask scheduler at {scheduler} ({e})") from None
            n_workers = max(1, len(client.scheduler_info().get("workers", {})))
        else:
            n_workers = workers or cpu
            threads = native_threads or max(1, cpu // n_workers)
            env = {k: str(threads) for k in ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS",
                                             "NUMBA_NUM_THREADS")}
            env["NUMBA_THREADING_LAYER"] = "omp"
            cluster = LocalCluster(n_workers=n_workers, threads_per_worker=1, processes=True, dashboard_address=None,
                                   silence_logs=logging.ERROR, env=env, memory_limit=0)
            client = Client(cluster)
            client.register_plugin(_die_with_parent_plugin())
        # on a cluster the workers' machines are unknown: leave their thread pools alone unless asked
        threads = native_threads if scheduler else (native_threads or max(1, cpu // n_workers))
        log.info("run: %d captures on %d workers (%s)", len(jobs), n_workers, scheduler or "embedded LocalCluster")
        try:
            futs = {client.submit(process_capture, pipeline, tuple(overrides), str(c.resolve()), str(w.resolve()),
                                  threads, key=f"rigdata-{c.name}-{os.getpid()}-{time.time_ns()}", pure=False, retries=1): (c, w)
                    for c, w in jobs}
            bar = tqdm(total=len(futs), desc="captures", unit="capture", disable=not progress)
            for fut in as_completed(futs):
                c, w = futs[fut]
                try:
                    o = CaptureOutcome(**fut.result())
                except KilledWorker as e:
                    o = CaptureOutcome(c.name, str(c), str(w), "failed", f"its worker died repeatedly ({e}); out of memory?")
                except Exception as e:
                    o = CaptureOutcome(c.name, str(c), str(w), "failed", f"{type(e).__name__}: {e}")
                outcomes.append(o)
                bar.set_postfix_str(f"{o.capture_id}: {o.status}")
                bar.update()
                if o.status == "failed":
                    log.error("run: %s failed: %s", o.capture_id, o.reason)
            bar.close()
        finally:
            client.close()
            if cluster is not None:
                cluster.close()
        outcomes.sort(key=lambda o: o.capture_id)
        pk = None
        good = [Path(o.work) for o in outcomes if o.status in ("done", "skipped")]
        if pack and good:
            pk = pack_stage.run(cfgs["pack"], good, out / "shards", progress=progress)
        res = RunResult(out, outcomes, pk, time.perf_counter() - t0)
        from rigdata.report import write_report

        res.report = write_report(res)
        from rigdata.io.jsonio import write_json

        write_json(out / "run.json", {"counts": res.counts(), "seconds": res.seconds, "workers": n_workers,
                                      "scheduler": scheduler or "embedded LocalCluster",
                                      "captures": [asdict(o) for o in outcomes]})
    return res
