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
hidden temporaries (``.rigdata-tmp-<name>-<pid>``), which the next run removes (nothing
else is ever removed); the lock is an ``flock`` that the kernel releases with the process.
OUT must be new, empty, or an earlier run's folder (marker ``.rigdata-output``).
"""

from __future__ import annotations

import fcntl
import logging
import os
import time
from dataclasses import asdict, dataclass, field
from pathlib import Path

from rigdata.errors import InputError, RigdataError
from rigdata.io.atomic import claim_output_dir, clean_tree, describe_os_error
from rigdata.io.capture import MANIFEST
from rigdata.io.layout import RunLayout

__all__ = [
    "CaptureOutcome",
    "RunResult",
    "find_captures",
    "process_capture",
    "run",
    "RunLock",
    "local_cluster",
]

log = logging.getLogger(__name__)
CONNECT_TIMEOUT_S = 30.0  # default deadline for reaching an external scheduler (--connect-timeout)
WORKER_TIMEOUT_S = 60.0  # an external cluster must have a worker within this (--worker-timeout)
STALL_TIMEOUT_S = 3600.0  # the longest time with no capture finished (--stall-timeout)
MAX_HANDSHAKE_BYTES = 1 << 20  # a Dask handshake frame is a few hundred bytes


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
    pack_error: str | None = None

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
        self.path = RunLayout(out).lock
        self.fd: int | None = None

    def __enter__(self) -> RunLock:
        self.path.parent.mkdir(parents=True, exist_ok=True)
        fd = os.open(self.path, os.O_RDWR | os.O_CREAT, 0o644)
        try:
            fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except BlockingIOError:
            holder = os.pread(fd, 200, 0).decode(errors="replace").strip()
            os.close(fd)
            raise InputError(
                f"another rigdata run is using this output folder ({holder or 'unknown process'}); "
                "wait for it to finish or stop it",
                self.path,
            ) from None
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
        if (p / MANIFEST).is_file():
            out.append(p)
        elif p.is_dir():
            # a killed `rigdata simulate` leaves .rigdata-tmp-<capture>-<pid>: never a capture
            subs = sorted(
                d
                for d in p.iterdir()
                if (d / MANIFEST).is_file() and not d.name.startswith(".rigdata-")
            )
            if not subs:
                raise InputError(
                    "neither a capture directory (no capture.json) nor a folder of captures", p
                )
            out.extend(subs)
        else:
            raise InputError("not a directory", p)
    return out


def _wait_for_workers(client, address: str, timeout: float) -> int:
    """The number of workers of the cluster, waiting at most ``timeout`` seconds for the first:
    a scheduler with no workers would otherwise hold every capture forever."""
    try:
        client.wait_for_workers(1, timeout=timeout)
    except Exception:  # distributed raises TimeoutError (its own or asyncio's)
        client.close()
        raise InputError(
            f"the Dask scheduler at {address} has no workers (waited {timeout:g} s, "
            "--worker-timeout): start workers (dask worker ADDRESS) or run without --scheduler"
        ) from None
    return max(1, len(client.scheduler_info().get("workers", {})))


def _finished(futs: dict, client, stall_timeout: float, worker_timeout: float, outcomes: list):
    """Yield the futures of ``futs`` as they finish. When none finishes within
    ``stall_timeout`` seconds, or the cluster has had no worker for ``worker_timeout``
    seconds, the pending ones are cancelled and recorded as failed in ``outcomes``."""
    from distributed import wait

    pending = set(futs)
    last = time.monotonic()
    no_workers_since = None
    while pending:
        step = min(5.0, stall_timeout, worker_timeout)
        try:
            done, pending = wait(pending, timeout=step, return_when="FIRST_COMPLETED")
        except TimeoutError:  # nothing finished within this step
            done = set()
        if done:
            last = time.monotonic()
            no_workers_since = None
            yield from done
            continue
        now = time.monotonic()
        try:
            n = len(client.scheduler_info().get("workers", {}))
        except Exception:
            n = 0
        no_workers_since = (no_workers_since or now) if n == 0 else None
        why = None
        if now - last > stall_timeout:
            why = f"no capture finished for {stall_timeout:g} s (--stall-timeout): the cluster is stuck"
        elif no_workers_since is not None and now - no_workers_since > worker_timeout:
            why = f"the cluster has had no worker for {worker_timeout:g} s (--worker-timeout)"
        if why:
            for f in pending:
                c, w = futs[f]
                f.cancel()
                outcomes.append(CaptureOutcome(c.name, str(c), str(w), "failed", why))
                log.error("run: %s failed: %s", c.name, why)
            return


def probe_scheduler(address: str, timeout: float) -> None:
    """Check within ``timeout`` seconds that ``address`` (``tcp://host:port``) is a Dask
    scheduler, before Dask's own client (whose connect can hang on a silent peer, or try to
    allocate exabytes when an HTTP server answers) touches it. A Dask server writes its
    handshake first: an 8-byte little-endian length, then that many bytes. Raises
    :class:`InputError` with what the peer did."""
    import socket
    import struct
    from urllib.parse import urlsplit

    u = urlsplit(address if "://" in address else f"tcp://{address}")
    if u.scheme not in ("tcp", "tls") or not u.hostname or not u.port:
        raise InputError(f"--scheduler {address!r}: expected tcp://HOST:PORT")
    if u.scheme == "tls":
        return  # the TLS handshake comes first; Dask's client is then bounded by the deadline thread
    deadline = time.monotonic() + timeout

    def left() -> float:
        return max(0.05, deadline - time.monotonic())

    try:
        with socket.create_connection((u.hostname, u.port), timeout=left()) as sock:
            head = b""
            while len(head) < 8:
                sock.settimeout(left())
                chunk = sock.recv(8 - len(head))
                if not chunk:
                    raise InputError(
                        f"the peer at {address} closed the connection without a Dask handshake"
                    )
                head += chunk
            if head[:4] in (b"HTTP", b"SSH-", b"<!DO", b"<htm"):
                raise InputError(
                    f"the peer at {address} is not a Dask scheduler (it speaks {head[:4].decode()}...)"
                )
            (n,) = struct.unpack("<Q", head)
            if not 0 < n <= MAX_HANDSHAKE_BYTES:
                raise InputError(
                    f"the peer at {address} is not a Dask scheduler (its first frame claims {n} bytes)"
                )
    except TimeoutError:
        raise InputError(
            f"the peer at {address} accepted the connection but sent no Dask handshake within "
            f"{timeout:g} s (--connect-timeout): not a Dask scheduler, or it is stuck"
        ) from None
    except OSError as e:
        raise InputError(
            f"cannot reach the Dask scheduler at {address} ({e.strerror or e})"
        ) from None


def connect_client(address: str, timeout: float):
    """A ``distributed.Client`` of the scheduler at ``address``, or :class:`InputError` within
    ``timeout`` seconds (plus a few for the client's own start), whatever the peer does."""
    import threading

    from dask.distributed import Client

    t0 = time.monotonic()
    probe_scheduler(address, timeout)
    box: dict = {}

    def connect() -> None:
        try:
            c = Client(address, timeout=max(1.0, timeout - (time.monotonic() - t0)))
            box["info"] = c.scheduler_info()
            box["client"] = c
        except BaseException as e:  # noqa: BLE001 - reported below, whatever it is
            box["error"] = e

    th = threading.Thread(target=connect, name="rigdata-scheduler-connect", daemon=True)
    th.start()
    th.join(max(1.0, timeout - (time.monotonic() - t0)) + 5.0)
    if th.is_alive():
        raise InputError(
            f"the Dask scheduler at {address} did not complete the connection within {timeout:g} s "
            "(--connect-timeout)"
        )
    if "error" in box:
        e = box["error"]
        raise InputError(
            f"cannot use the Dask scheduler at {address} ({type(e).__name__}: {str(e)[:200]})"
        )
    return box["client"], box["info"]


def _limit_threads(n: int) -> None:
    """Cap the native thread pools of this (worker) process at ``n``."""
    import cv2

    cv2.setNumThreads(n)
    try:
        import numba

        numba.set_num_threads(max(1, min(n, numba.config.NUMBA_NUM_THREADS)))
    except Exception:  # pragma: no cover
        pass


def process_capture(
    pipeline: str | None,
    overrides: tuple[str, ...],
    capture_dir: str,
    work: str,
    native_threads: int = 0,
) -> dict:
    """Every stage of one capture; never raises for bad input (returns a failed outcome)."""
    import traceback

    from rigdata import config
    from rigdata.io.capture import check_capture
    from rigdata.stages import STAGES

    t0 = time.perf_counter()
    if native_threads:
        _limit_threads(native_threads)
    cid = Path(capture_dir).name
    out = CaptureOutcome(cid, str(capture_dir), str(work), "failed")
    try:
        cap, problems = check_capture(Path(capture_dir))
        problems = [p for p in problems if p.severity == "error"]
        if problems:
            raise InputError(
                "invalid capture: "
                + "; ".join(str(p) for p in problems[:5])
                + (f" (+{len(problems) - 5} more)" if len(problems) > 5 else "")
            )
        out.capture_id = cap.capture_id
        cfgs = config.build(pipeline, overrides)
        out.stages = {}
        for st in STAGES:  # every stage in pipeline order, each reused when current
            r = st.run(cfgs[st.name], work, capture=capture_dir, progress=False)
            out.stages[st.name] = r.reused
        out.stages = {k: "reused" if v else "done" for k, v in out.stages.items()}
        out.status = "skipped" if all(v == "reused" for v in out.stages.values()) else "done"
    except RigdataError as e:
        out.reason = str(e)
    except OSError as e:
        if (why := describe_os_error(e)) is None:
            out.reason = f"internal error: {type(e).__name__}: {e}"
            log.error("%s: %s", capture_dir, traceback.format_exc())
        else:
            out.reason = why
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
                # PR_SET_PDEATHSIG
                ctypes.CDLL("libc.so.6", use_errno=True).prctl(1, signal.SIGKILL)
            except OSError:
                pass
            if os.getppid() == 1:
                os._exit(1)

    return _DieWithParent()


#: workers and native threads a process may ask for, per core of this machine (more only
#: thrash: each worker holds a capture's images and sweeps in memory)
MAX_PER_CORE = 4


def check_parallelism(workers: int | None, native_threads: int) -> None:
    """``--workers`` and ``--native-threads``: 1 .. :data:`MAX_PER_CORE` x the cores (0 / None =
    automatic). Raises :class:`InputError` naming the option, before any process starts."""
    cpu = os.cpu_count() or 1
    for opt, v in (("--workers", workers), ("--native-threads", native_threads)):
        if v is None or v == 0:
            continue
        if not 1 <= v <= MAX_PER_CORE * cpu:
            raise InputError(
                f"{opt} {v}: must be within 1..{MAX_PER_CORE * cpu} ({MAX_PER_CORE} per core of "
                f"this machine's {cpu}); more processes or threads only exhaust it"
            )


def run(
    pipeline: str | Path | None,
    captures: list[str | Path],
    out: str | Path,
    workers: int | None = None,
    scheduler: str | None = None,
    overrides: tuple[str, ...] = (),
    native_threads: int = 0,
    progress: bool = True,
    pack: bool = True,
    connect_timeout: float = CONNECT_TIMEOUT_S,
    worker_timeout: float = WORKER_TIMEOUT_S,
    stall_timeout: float = STALL_TIMEOUT_S,
) -> RunResult:
    """Run every stage for ``captures`` into ``out``; see the module doc. On an external
    scheduler, a cluster with no worker within ``worker_timeout`` seconds fails before any work,
    and captures still pending when no capture has finished for ``stall_timeout`` seconds (every
    worker gone, or stuck) are failed, so that no wait is without a deadline."""
    from rigdata import config

    t0 = time.perf_counter()
    if logging.getLogger().getEffectiveLevel() > logging.DEBUG:
        # Dask's chatter only at debug level
        for name in (
            "distributed",
            "dask",
            "tornado",
            "bokeh",
        ):
            logging.getLogger(name).setLevel(logging.ERROR)
    out = Path(out)
    lay = RunLayout(out)
    caps = find_captures(captures)
    cfgs = config.build(pipeline, overrides)  # configuration errors before any work
    pipeline = str(Path(pipeline).resolve()) if pipeline else None
    check_parallelism(workers, native_threads)
    if not 0 < connect_timeout <= 3600:
        raise InputError(f"--connect-timeout {connect_timeout}: must be within 0..3600 s")
    # never fill or clean a folder that is not ours
    claim_output_dir(out, "run", "the run folder (run -o)", own=(lay.lock.name,))
    with RunLock(out):
        n = clean_tree(out)
        if n:
            log.info("run: removed %d temporaries left by an interrupted run", n)
        outcomes: list[CaptureOutcome] = []
        jobs = _jobs(caps, lay, outcomes)
        client, cluster, n_workers, threads = _cluster(
            scheduler, workers, native_threads, connect_timeout, worker_timeout
        )
        log.info(
            "run: %d captures on %d workers (%s)",
            len(jobs),
            n_workers,
            scheduler or "embedded LocalCluster",
        )
        try:
            futs = {
                client.submit(
                    process_capture,
                    pipeline,
                    tuple(overrides),
                    str(c.resolve()),
                    str(w.resolve()),
                    threads,
                    key=f"rigdata-{c.name}-{os.getpid()}-{time.time_ns()}",
                    pure=False,
                    retries=1,
                ): (c, w)
                for c, w in jobs
            }
            _collect(futs, client, stall_timeout, worker_timeout, outcomes, progress)
        finally:
            client.close()
            if cluster is not None:
                cluster.close()
        outcomes.sort(key=lambda o: o.capture_id)
        res = RunResult(out, outcomes, None, 0.0)
        _pack_and_report(res, cfgs, lay, pack, progress, t0, n_workers, scheduler)
    return res


def _jobs(caps: list[Path], lay: RunLayout, outcomes: list) -> list[tuple[Path, Path]]:
    """``(capture, work folder)`` of each capture; a second capture folder of the same name is
    recorded as failed in ``outcomes`` (its work folder would be the first one's)."""
    seen: dict[str, Path] = {}
    jobs = []
    for c in caps:
        name = c.name
        if name in seen:
            outcomes.append(
                CaptureOutcome(
                    name, str(c), "", "failed", f"same capture folder name as {seen[name]}"
                )
            )
            continue
        seen[name] = c
        jobs.append((c, lay.work(name).root))
    return jobs


def _cluster(
    scheduler, workers, native_threads: int, connect_timeout: float, worker_timeout: float
):
    """The Dask client: of the external ``scheduler`` (its workers waited for, with a deadline),
    or of an embedded ``LocalCluster`` of ``workers`` processes with one thread each and their
    native thread pools capped. Returns ``(client, cluster or None, workers, native threads)``."""
    cpu = os.cpu_count() or 1
    if scheduler:
        client, info = connect_client(scheduler, connect_timeout)
        n_workers = _wait_for_workers(client, scheduler, worker_timeout)
        # on a cluster the workers' machines are unknown: leave their thread pools alone unless asked
        return client, None, n_workers, native_threads
    return local_cluster(workers or cpu, native_threads)


def local_cluster(n_workers: int, native_threads: int = 0):
    """An embedded Dask ``LocalCluster`` of ``n_workers`` processes with one task thread each,
    their native thread pools (OpenMP, BLAS, numba; torch reads ``OMP_NUM_THREADS``) capped at
    ``native_threads`` (0 = the machine's cores over the workers), each worker ending with
    this process. Returns ``(client, cluster, n_workers, native threads)``."""
    from dask.distributed import Client, LocalCluster

    cpu = os.cpu_count() or 1
    threads = native_threads or max(1, cpu // n_workers)
    env = {
        k: str(threads)
        for k in ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS", "NUMBA_NUM_THREADS")
    }
    env["NUMBA_THREADING_LAYER"] = "omp"
    # Dask starts its workers with MALLOC_TRIM_THRESHOLD_=65536 (its config's
    # distributed.nanny.pre-spawn-environ) to hand freed memory back at once. Setting that
    # variable at all switches off glibc's dynamic mmap threshold (mallopt(3), M_MMAP_THRESHOLD):
    # every array over 128 KiB is then mapped afresh and unmapped when freed, page faults
    # included. A `small` training step took 0.70 s a step in such a worker against 0.34 s
    # without (two thirds of the time in the kernel). Our workers keep glibc's defaults.
    import dask

    pre = dict(dask.config.get("distributed.nanny.pre-spawn-environ", default={}) or {})
    pre.pop("MALLOC_TRIM_THRESHOLD_", None)
    with dask.config.set({"distributed.nanny.pre-spawn-environ": pre}):
        cluster = LocalCluster(
            n_workers=n_workers,
            threads_per_worker=1,
            processes=True,
            dashboard_address=None,
            silence_logs=logging.ERROR,
            env=env,
            memory_limit=0,
        )
    client = Client(cluster)
    client.register_plugin(_die_with_parent_plugin())
    return client, cluster, n_workers, threads


def _collect(futs: dict, client, stall_timeout, worker_timeout, outcomes: list, progress: bool):
    """Every capture's outcome into ``outcomes`` as it finishes (a worker that died repeatedly,
    or a task that raised, is a failed capture, never the run's end)."""
    from distributed import KilledWorker
    from tqdm import tqdm

    bar = tqdm(total=len(futs), desc="captures", unit="capture", disable=not progress)
    for fut in _finished(futs, client, stall_timeout, worker_timeout, outcomes):
        c, w = futs[fut]
        try:
            o = CaptureOutcome(**fut.result())
        except KilledWorker as e:
            o = CaptureOutcome(
                c.name,
                str(c),
                str(w),
                "failed",
                f"its worker died repeatedly ({e}); out of memory?",
            )
        except Exception as e:
            o = CaptureOutcome(c.name, str(c), str(w), "failed", f"{type(e).__name__}: {e}")
        outcomes.append(o)
        bar.set_postfix_str(f"{o.capture_id}: {o.status}")
        bar.update()
        if o.status == "failed":
            log.error("run: %s failed: %s", o.capture_id, o.reason)
    bar.close()


def _pack_and_report(
    res, cfgs, lay: RunLayout, pack: bool, progress: bool, t0, n_workers, scheduler
):
    """The finished captures packed into ``OUT/shards/`` (a packing error is reported, not
    raised), then ``report.html``, ``report.json`` and ``run.json``."""
    from rigdata.io.jsonio import write_json
    from rigdata.report import write_report
    from rigdata.stages import pack as pack_stage

    good = [Path(o.work) for o in res.outcomes if o.status in ("done", "skipped")]
    pack_error = None
    if pack and good:
        try:
            res.pack = pack_stage.run(cfgs["pack"], good, lay.shards, progress=progress)
        except RigdataError as e:  # the report is still written, and says so
            pack_error = str(e)
            log.error("run: packing failed: %s", e)
    res.seconds = time.perf_counter() - t0
    res.pack_error = pack_error
    res.report = write_report(res)
    write_json(
        lay.summary,
        {
            "counts": res.counts(),
            "seconds": res.seconds,
            "workers": n_workers,
            "pack_error": pack_error,
            "scheduler": scheduler or "embedded LocalCluster",
            "captures": [asdict(o) for o in res.outcomes],
        },
    )
