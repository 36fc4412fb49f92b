"""Benchmarks: ``python -m rigdata.bench mvs|sfm|gt|run|pack|train`` (or ``rigdata bench ...``).

``gt`` is in :mod:`rigdata.bench_gt`.

``run`` measures the scaling of ``rigdata run`` (workers 2 vs 1); ``pack`` the
packing throughput. See their docstrings.

``mvs`` compares the exact joint bilateral filter (``cv2.ximgproc``) with the
fast bilateral grid in one process on the same cost slices of a ``paper``
capture at the paper's settings (1008x756, 256 planes, 9 neighbours, sigma 3 px /
12.5):

* speed: seconds per full-size (1008x756) slice for each filter (the exact one on
  ``--exact-slices`` slices, the fast one on every plane), and their ratio;
* agreement: on a centre crop (``--crop``, default 320x240, so the exact filter
  can run on all 256 planes), the fraction of pixels whose exact argmin is
  unambiguous (the best filtered cost is at least ``--margin`` (relative) below the
  best cost outside +-1 plane) that the fast filter puts within +-1 plane;
* the wall time of a whole ``build-gt`` of the capture (SfM included).

The last line printed is a JSON object with all figures.
"""

from __future__ import annotations

import json
import logging
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

from rigdata.io.layout import TruthLayout

__all__ = ["bench_mvs", "bench_run", "bench_pack", "bench_sfm", "main"]

log = logging.getLogger(__name__)


def bench_mvs(
    capture: Path | None = None,
    crop: tuple[int, int] = (320, 240),
    exact_slices: int = 3,
    margin: float = 0.05,
    build_gt: bool = True,
    planes: int = 256,
) -> dict:
    import cv2

    from rigdata import config
    from rigdata.geometry.planesweep import inverse_depth_planes, plane_homography
    from rigdata.io.calibration import load_calibration
    from rigdata.io.capture import load_capture
    from rigdata.io.images import read_png
    from rigdata.mvs.bilateral import BilateralGrid, exact_joint_bilateral
    from rigdata.mvs.sad import accumulate_sad, mean_cost
    from rigdata.sim import simulate as sim
    from rigdata.stages import build_gt as bgt
    from rigdata.stages import mvs

    tmp = Path(tempfile.mkdtemp(prefix="rigdata-bench-"))
    if capture is None:
        log.info("simulating a paper capture (seed 0)")
        capture = sim.run(tmp / "caps", count=1, seed=0, preset="paper", progress=False)[0]
    cap = load_capture(capture)
    calib = load_calibration(TruthLayout.of_capture(capture).calibration, cap)
    cfg = config.build(
        Path(__file__).resolve().parents[1] / "pipelines" / "du2net.toml",
        [f"mvs.num_planes={planes}"],
    )["mvs"]
    cams = mvs.mvs_cameras(cap, calib, cfg)
    ref_id = f"{cap.center_phone}_wide"
    gray = {  # onto the undistorted MVS cameras, as the MVS stage
        v.id: mvs.undistort_gray(
            mvs.prepare_gray(read_png(v.image), (cams[v.id].width, cams[v.id].height)),
            mvs.undistort_map(calib[v.id][0], cams[v.id]),
        )
        for v in cap.views
    }
    ref, rc, rp = gray[ref_id], cams[ref_id], calib[ref_id][1]
    H, W = ref.shape
    cw, ch = crop
    y0, x0 = (H - ch) // 2, (W - cw) // 2
    guide = ref.astype(np.float32)
    t0 = time.perf_counter()
    grid_full = BilateralGrid(guide, cfg.sigma_spatial, cfg.sigma_range, cfg.grid_oversample)
    t_setup = time.perf_counter() - t0
    grid_crop = BilateralGrid(
        guide[y0 : y0 + ch, x0 : x0 + cw], cfg.sigma_spatial, cfg.sigma_range, cfg.grid_oversample
    )
    srcs = [(gray[s], cams[s], calib[s][1] @ rp.inverse()) for s in gray if s != ref_id]
    acc = np.zeros((H, W), np.float32)
    cnt = np.zeros((H, W), np.int32)
    seen = np.zeros((H, W), np.bool_)
    cost = np.empty((H, W), np.float32)
    vol_exact = np.empty((planes, ch, cw), np.float32)
    vol_fast = np.empty((planes, ch, cw), np.float32)
    t_fast = t_exact_full = t_exact_crop = t_cost = 0.0
    exact_done = 0
    for k, d in enumerate(inverse_depth_planes(planes, cfg.near_m, cfg.far_m)):
        t0 = time.perf_counter()
        for img, cam, rel in srcs:
            Hm = plane_homography(rc, cam, rel, float(d))
            w = cv2.warpPerspective(
                img, Hm, (W, H), flags=cv2.INTER_LINEAR | cv2.WARP_INVERSE_MAP, borderValue=0
            )
            accumulate_sad(ref, w, acc, cnt)
        mean_cost(
            acc,
            cnt,
            np.float32(cfg.invalid_cost),
            cost,
            seen,
            max(1, min(cfg.min_views, len(srcs))),
        )
        t_cost += time.perf_counter() - t0
        t0 = time.perf_counter()
        grid_full.filter(cost)
        t_fast += time.perf_counter() - t0
        if exact_done < exact_slices and k % max(1, planes // exact_slices) == 0:
            t0 = time.perf_counter()
            exact_joint_bilateral(cost, guide, cfg.sigma_spatial, cfg.sigma_range)
            t_exact_full += time.perf_counter() - t0
            exact_done += 1
        c = np.ascontiguousarray(cost[y0 : y0 + ch, x0 : x0 + cw])
        t0 = time.perf_counter()
        vol_exact[k] = exact_joint_bilateral(
            c, guide[y0 : y0 + ch, x0 : x0 + cw], cfg.sigma_spatial, cfg.sigma_range
        )
        t_exact_crop += time.perf_counter() - t0
        vol_fast[k] = grid_crop.filter(c)
    best_e = vol_exact.argmin(0)
    best_f = vol_fast.argmin(0)
    c1 = np.take_along_axis(vol_exact, best_e[None], 0)[0]
    ks = np.arange(planes)[:, None, None]
    far = np.abs(ks - best_e[None]) > 1
    c2 = np.where(far, vol_exact, np.inf).min(0)
    unamb = (c2 - c1) > margin * np.maximum(c1, 1e-3)
    agree = np.abs(best_f - best_e) <= 1
    fast_per_slice = t_fast / planes
    exact_per_slice = t_exact_full / max(1, exact_done)
    out = {
        "capture": str(capture),
        "settings": {
            "size": [W, H],
            "planes": planes,
            "neighbours": len(srcs),
            "sigma_spatial": cfg.sigma_spatial,
            "sigma_range": cfg.sigma_range,
            "crop": [cw, ch],
            "margin": margin,
        },
        "fast_seconds_per_slice": round(fast_per_slice, 5),
        "exact_seconds_per_slice": round(exact_per_slice, 4),
        "speed_ratio": round(exact_per_slice / fast_per_slice, 1),
        "fast_seconds_view": round(t_fast + t_setup, 2),
        "exact_seconds_view_extrapolated": round(exact_per_slice * planes, 1),
        "exact_seconds_capture_extrapolated": round(exact_per_slice * planes * len(gray), 1),
        "cost_seconds_view": round(t_cost, 2),
        "exact_seconds_crop_all_planes": round(t_exact_crop, 2),
        "unambiguous_fraction": round(float(unamb.mean()), 4),
        "plane_agreement": round(float(agree[unamb].mean()), 4),
        "plane_agreement_all_pixels": round(float(agree.mean()), 4),
    }
    if build_gt:
        cfgs = config.build(Path(__file__).resolve().parents[1] / "pipelines" / "du2net.toml")
        from rigdata.errors import RigdataError

        t0 = time.perf_counter()
        try:
            r = bgt.run(cfgs, capture, tmp / "work", progress=False)
            out["build_gt_calibration"] = "sfm"
        except (
            RigdataError
        ) as e:  # SfM can fail on a hard capture: time the rest with the truth calibration
            out["build_gt_sfm_error"] = str(e)[:300]
            t0 = time.perf_counter()
            r = bgt.run(
                cfgs,
                capture,
                tmp / "work2",
                calibration=TruthLayout.of_capture(capture).calibration,
                progress=False,
            )
            out["build_gt_calibration"] = "truth (SfM failed)"
        out["build_gt_seconds"] = round(time.perf_counter() - t0, 1)
        out["build_gt_stage_seconds"] = {k: round(v, 1) for k, v in r.seconds.items()}
    return out


# pipelines/fast.toml with a given calibration (the simulator's, copied into each capture),
# so the figure is the runner's, not SfM's luck
SCALING_PIPELINE = Path(__file__).resolve().parents[1] / "pipelines" / "fast-calibrated.toml"


def bench_run(count: int = 4, preset: str = "small", repeat: int = 1) -> dict:
    """``rigdata run`` over ``count`` captures with 1 and with 2 workers, in one process.

    Each configuration starts from an empty OUT, after an untimed warm-up run (numba's
    compilation). Measured twice: with one native thread
    per worker in both (the runner's own scaling), and with the default native threads
    (cores / workers, what a user gets: one worker then already uses both cores).
    """
    import shutil

    from rigdata import runner
    from rigdata.sim import simulate as sim

    tmp = Path(tempfile.mkdtemp(prefix="rigdata-bench-run-"))
    caps = sim.run(tmp / "caps", count=count, seed=100, preset=preset, progress=False)
    for c in caps:
        shutil.copy(TruthLayout.of_capture(c).calibration, c / "calibration.json")
    # an untimed warm-up on one capture: on a checkout's first run numba compiles its kernels
    # into its on-disk cache (20-30 s), which would otherwise be charged to the configuration
    # that runs first (measured: 2.40x "scaling" cold against 1.57x warm)
    shutil.copytree(caps[0], tmp / "warm" / caps[0].name)
    warm = runner.run(SCALING_PIPELINE, [tmp / "warm"], tmp / "out-warm", workers=1, progress=False)
    if warm.failed:
        raise RuntimeError(
            f"bench run: {warm.failed[0].capture_id} failed: {warm.failed[0].reason}"
        )
    times: dict[str, list[float]] = {}
    for rep in range(repeat):
        for label, workers, nt in (
            ("w1_t1", 1, 1),
            ("w2_t1", 2, 1),
            ("w1_default", 1, 0),
            ("w2_default", 2, 0),
        ):
            out = tmp / f"out-{label}-{rep}"
            t0 = time.perf_counter()
            r = runner.run(
                SCALING_PIPELINE,
                [tmp / "caps"],
                out,
                workers=workers,
                native_threads=nt,
                progress=False,
            )
            times.setdefault(label, []).append(time.perf_counter() - t0)
            if r.failed:
                raise RuntimeError(
                    f"bench run: {r.failed[0].capture_id} failed: {r.failed[0].reason}"
                )
            shutil.rmtree(out, ignore_errors=True)
    med = {k: float(np.median(v)) for k, v in times.items()}
    shutil.rmtree(tmp, ignore_errors=True)
    return {
        "captures": count,
        "preset": preset,
        "repeat": repeat,
        "seconds": {k: round(v, 2) for k, v in med.items()},
        "scaling_one_thread_per_worker": round(med["w1_t1"] / med["w2_t1"], 3),
        "scaling_default_threads": round(med["w1_default"] / med["w2_default"], 3),
    }


def bench_pack(work: Path, copies: int = 24, repeat: int = 3) -> dict:
    """``rigdata pack`` throughput: ``copies`` copies of one finished work folder (each given
    its own capture id), packed ``repeat`` times; MB (10^6 bytes) of shard output per second."""
    import shutil

    from rigdata.io.jsonio import read_json, write_json
    from rigdata.io.layout import WorkLayout
    from rigdata.stages import pack

    tmp = Path(tempfile.mkdtemp(prefix="rigdata-bench-pack-"))
    works = tmp / "works"
    for i in range(copies):
        dst = works / f"copy{i:03d}"
        shutil.copytree(work, dst, ignore=shutil.ignore_patterns("sfm", "mvs", "confidence"))
        rec = read_json(WorkLayout(dst).record("rectify"))
        rec["capture_id"] = f"{rec.get('capture_id', 'capture')}-copy{i:03d}"
        write_json(WorkLayout(dst).record("rectify"), rec)
    secs, nbytes = [], 0
    for r in range(repeat):
        t0 = time.perf_counter()
        res = pack.run(pack.PackConfig(), [works], tmp / f"shards{r}", force=True, progress=False)
        secs.append(time.perf_counter() - t0)
        nbytes = res.bytes
        shutil.rmtree(tmp / f"shards{r}")
    shutil.rmtree(tmp, ignore_errors=True)
    med = float(np.median(secs))
    return {
        "samples": copies,
        "shard_bytes": nbytes,
        "seconds_median": round(med, 3),
        "seconds": [round(s, 3) for s in secs],
        "throughput_MB_per_s": round(nbytes / 1e6 / med, 1),
    }


def bench_train(
    width: int = 560,
    height: int = 448,
    dp_width: int = 1250,
    dp_height: int = 1000,
    device: str = "cpu",
    steps: int = 5,
    variant: str = "du2net",
) -> dict:
    """One Du2Net training step (forward, backward, Adam) at ``width x height``, batch 1, with
    dual-pixel images of ``dp_width x dp_height``; median over ``steps`` after one warm-up."""
    import torch

    from rigdata.train.losses import total_loss
    from rigdata.train.model import Du2Net

    dev = torch.device(device)
    torch.manual_seed(0)
    m = Du2Net(variant).to(dev)
    opt = torch.optim.Adam(m.parameters(), lr=3e-5)
    left, right = (
        torch.rand(1, 3, height, width, device=dev),
        torch.rand(1, 3, height, width, device=dev),
    )
    dp = torch.rand(1, 2, dp_height, dp_width, device=dev)
    ys, xs = torch.meshgrid(
        torch.arange(height, device=dev, dtype=torch.float32),
        torch.arange(width, device=dev, dtype=torch.float32),
        indexing="ij",
    )
    s = 0.7  # rectified px -> DP px, about the paper preset's
    w_r = torch.stack(
        [(xs - width / 2) * s + dp_width / 2, (ys - height / 2) * s + dp_height / 2], -1
    )[None]
    gt = torch.rand(1, 1, height, width, device=dev) * 64
    conf = torch.ones_like(gt)
    lam = {"dp": 1.0, "dc": 10.0, "unref": 1.0, "ref": 1.0}
    times = []
    for i in range(steps + 1):
        if dev.type == "cuda":
            torch.cuda.synchronize()
        t0 = time.perf_counter()
        o = m({"left": left, "right": right, "dp": dp, "w_r": w_r})
        loss, _ = total_loss(o, gt, conf, lam)
        opt.zero_grad(set_to_none=True)
        loss.backward()
        opt.step()
        if dev.type == "cuda":
            torch.cuda.synchronize()
        if i:
            times.append(time.perf_counter() - t0)
    name = (
        torch.cuda.get_device_name(dev)
        if dev.type == "cuda"
        else f"cpu ({torch.get_num_threads()} threads)"
    )
    return {
        "variant": variant,
        "size": [width, height],
        "dp_size": [dp_width, dp_height],
        "device": name,
        "step_ms_median": round(1000 * float(np.median(times)), 1),
        "step_ms": [round(1000 * t, 1) for t in times],
    }


def bench_sfm(
    captures: list[Path], pipeline: Path | None = None, overrides: tuple[str, ...] = (), echo=print
) -> dict:
    """SfM success, attempts, time and accuracy on simulated ``captures`` (each with ``truth/``),
    one after another, each into a fresh work folder. Accuracy is the audit's (relative to the
    centre wide camera, maximum over the views); targets: 0.1 deg, 2 mm, 0.5 %."""
    import shutil

    from rigdata import config
    from rigdata.errors import RigdataError
    from rigdata.io.jsonio import read_json
    from rigdata.io.layout import WorkLayout
    from rigdata.stages import audit
    from rigdata.stages import sfm as sfm_stage

    cfg = config.build(pipeline, overrides)["sfm"]
    rows = []
    echo(
        f"{'capture':28s} {'ok':>3s} {'att':>3s} {'first':>5s} {'seconds':>7s} {'rot deg':>8s} {'centre mm':>9s} "
        f"{'focal %':>7s} {'tracks':>6s}  reason"
    )
    for cap in captures:
        tmp = Path(tempfile.mkdtemp(prefix="rigdata-bench-sfm-"))
        t0 = time.perf_counter()
        row: dict = {"capture": cap.name}
        try:
            res = sfm_stage.run(cfg, cap, tmp / "w")
            row["seconds"] = round(time.perf_counter() - t0, 1)
            st = res.stats
            s = audit.sfm_errors(
                read_json(res.calibration),
                read_json(TruthLayout.of_capture(cap).calibration),
                audit_ref(cap),
            )["summary"]
            row |= {
                "ok": True,
                "attempts": st.get("num_attempts"),
                "first_attempt": st.get("num_attempts") == 1,
                "tracks": st.get("num_tracks"),
                "rotation_deg": s["max_rotation_deg"],
                "centre_mm": s["max_centre_mm"],
                "focal_pct": s["max_abs_focal_pct"],
                "reason": "",
            }
            row["within_targets"] = (
                s["max_rotation_deg"] <= 0.1
                and s["max_centre_mm"] <= 2
                and s["max_abs_focal_pct"] <= 0.5
            )
        except RigdataError as e:
            row["seconds"] = round(time.perf_counter() - t0, 1)
            summary = WorkLayout(tmp / "w").sfm_attempts
            att = read_json(summary)["attempts"] if summary.is_file() else []
            row |= {
                "ok": False,
                "attempts": len(att),
                "first_attempt": False,
                "reason": str(e).splitlines()[0][:200],
                "attempt_results": [a.get("result", "")[:200] for a in att],
            }
        finally:
            shutil.rmtree(tmp, ignore_errors=True)
        rows.append(row)
        f = lambda k, fmt, row=row: format(row[k], fmt) if row.get(k) is not None else "-"
        echo(
            f"{row['capture']:28s} {'yes' if row['ok'] else 'NO':>3s} {row['attempts'] or 0:>3d} "
            f"{'yes' if row['first_attempt'] else 'no':>5s} {row['seconds']:>7.1f} {f('rotation_deg', '8.4f'):>8s} "
            f"{f('centre_mm', '9.3f'):>9s} {f('focal_pct', '7.3f'):>7s} {f('tracks', '6d'):>6s}  {row['reason']}"
        )
    ok = [r for r in rows if r["ok"]]
    secs = sorted(r["seconds"] for r in rows)
    res = {
        "captures": len(rows),
        "solved": len(ok),
        "first_attempt": sum(r["first_attempt"] for r in rows),
        "within_targets": sum(bool(r.get("within_targets")) for r in ok),
        "median_seconds": float(np.median(secs)) if secs else None,
        "max_seconds": max(secs) if secs else None,
        "max_rotation_deg": max((r["rotation_deg"] for r in ok), default=None),
        "max_centre_mm": max((r["centre_mm"] for r in ok), default=None),
        "max_focal_pct": max((r["focal_pct"] for r in ok), default=None),
        "pipeline": str(pipeline) if pipeline else None,
        "overrides": list(overrides),
        "rows": rows,
    }
    echo(
        f"solved {res['solved']}/{res['captures']}, first attempt {res['first_attempt']}, within the paper targets "
        f"{res['within_targets']}, median {res['median_seconds']} s, max {res['max_seconds']} s"
    )
    return res


def audit_ref(cap: Path) -> str:
    """The centre wide view of a capture (the audit's reference)."""
    from rigdata.io.capture import load_capture

    c = load_capture(cap, check_files=False)
    return c.phone_view(c.center_phone, "wide").id


def main(argv: list[str] | None = None) -> int:
    import click

    @click.group()
    def cli():
        """rigdata benchmarks."""

    @cli.command("mvs")
    @click.option(
        "--capture",
        type=click.Path(exists=True, file_okay=False, path_type=Path),
        default=None,
        help="A paper-preset capture with truth/ (default: simulate one).",
    )
    @click.option("--crop", default="320x240", show_default=True, help="Agreement crop, W x H.")
    @click.option(
        "--exact-slices", default=3, show_default=True, help="Full-size exact slices to time."
    )
    @click.option("--planes", default=256, show_default=True)
    @click.option("--no-build-gt", is_flag=True, help="Skip timing a whole build-gt.")
    def mvs_cmd(capture, crop, exact_slices, planes, no_build_gt):
        """Exact vs fast cost filtering: speed ratio, plane agreement, build-gt seconds."""
        w, h = (int(x) for x in crop.lower().split("x"))
        res = bench_mvs(capture, (w, h), exact_slices, build_gt=not no_build_gt, planes=planes)
        for k, v in res.items():
            if k != "settings":
                click.echo(f"{k}: {v}", err=True)
        click.echo(json.dumps(res))

    @cli.command("run")
    @click.option("--count", default=4, show_default=True, help="Captures to simulate.")
    @click.option(
        "--preset",
        default="small",
        show_default=True,
        type=click.Choice(["tiny", "small", "paper"]),
    )
    @click.option(
        "--repeat",
        default=1,
        show_default=True,
        help="Repeat each configuration; medians reported.",
    )
    def run_cmd(count, preset, repeat):
        """Scaling of `rigdata run`: --workers 2 against --workers 1, in one process."""
        res = bench_run(count, preset, repeat)
        click.echo(json.dumps(res))

    @cli.command("pack")
    @click.argument("work", type=click.Path(exists=True, file_okay=False, path_type=Path))
    @click.option("--copies", default=24, show_default=True)
    @click.option("--repeat", default=3, show_default=True)
    def pack_cmd(work, copies, repeat):
        """Pack throughput (MB/s of shard output) on copies of one finished WORK folder."""
        click.echo(json.dumps(bench_pack(work, copies, repeat)))

    @cli.command("sfm")
    @click.argument(
        "captures", nargs=-1, type=click.Path(exists=True, file_okay=False, path_type=Path)
    )
    @click.option(
        "--preset",
        default="paper",
        show_default=True,
        type=click.Choice(["tiny", "small", "paper"]),
        help="Without CAPTURES: simulate this preset.",
    )
    @click.option(
        "--seed",
        default=7000,
        show_default=True,
        help="Without CAPTURES: base seed of the simulated captures.",
    )
    @click.option(
        "--count", default=8, show_default=True, help="Without CAPTURES: how many to simulate."
    )
    @click.option("--pipeline", type=click.Path(dir_okay=False, path_type=Path), default=None)
    @click.option("--set", "overrides", multiple=True, metavar="STAGE.KEY=VALUE")
    def sfm_cmd(captures, preset, seed, count, pipeline, overrides):
        """SfM success rate, attempts, time and accuracy on simulated captures (CAPTURES: capture
        folders or folders of them, each with truth/; default: simulate --count of --preset)."""
        from rigdata.runner import find_captures
        from rigdata.sim import simulate as sim

        if captures:
            caps = find_captures(list(captures))
        else:
            caps = sim.run(
                Path(tempfile.mkdtemp(prefix="rigdata-bench-caps-")),
                count=count,
                seed=seed,
                preset=preset,
                progress=False,
            )
        res = bench_sfm(caps, pipeline, tuple(overrides), echo=lambda m: click.echo(m, err=True))
        click.echo(json.dumps(res))

    from rigdata import bench_gt as bgt_mod

    @cli.command("gt")
    @bgt_mod.main_options
    def gt_cmd(
        out,
        seeds,
        preset,
        pipeline,
        calibration,
        workers,
        textures,
        distortion,
        overrides,
        time_against,
        label,
    ):
        """Ground-truth quality on simulated captures: coverage, disparity errors, occlusion
        precision/recall, sparsification, time per stage; per capture and the mean (last line JSON).
        See rigdata/bench_gt.py for the figures' definitions."""
        try:
            seed_list = tuple(int(x) for x in seeds.split(",") if x.strip())
        except ValueError:
            raise click.BadParameter(
                f"not a comma-separated list of integers: {seeds!r}", param_hint="--seeds"
            ) from None
        kinds = ("noise", "natural") if textures == "both" else (textures,)
        results = [
            bgt_mod.bench_gt(
                out,
                seed_list,
                preset,
                pipeline,
                calibration,
                workers,
                kind,
                tuple(overrides),
                label=f"{label}-{kind}" if label and len(kinds) > 1 else label,
                echo=lambda m: click.echo(m, err=True),
                distortion=distortion,
                time_against=time_against,
            )
            for kind in kinds
        ]
        click.echo(json.dumps(results[0] if len(results) == 1 else {"runs": results}))

    @cli.command("real")
    @click.option(
        "--out",
        type=click.Path(file_okay=False, path_type=Path),
        required=True,
        help="Folder for the capture, its work folder and real.json (replaced).",
    )
    @click.option("--pipeline", type=click.Path(dir_okay=False, path_type=Path), default=None)
    @click.option("--set", "overrides", multiple=True, metavar="STAGE.KEY=VALUE")
    @click.option(
        "--scale",
        default=0.5,
        show_default=True,
        type=click.FloatRange(0.1, 1.0),
        help="Evaluation size relative to the full 1282x1110 pair.",
    )
    def real_cmd(out, pipeline, overrides, scale):
        """A real pair with real ground truth (Middlebury Aloe, opencv-doc) beside OpenCV SGBM:
        density, bad-2, MAE at SGBM's density and at C >= 0.5 (see rigdata/bench_real.py)."""
        from rigdata.bench_real import bench_real

        res = bench_real(
            out, pipeline, tuple(overrides), scale, echo=lambda m: click.echo(m, err=True)
        )
        click.echo(json.dumps(res))

    @cli.command("train")
    @click.option(
        "--size",
        default="560x448",
        show_default=True,
        help="Rectified size, W x H (paper: 448x560).",
    )
    @click.option(
        "--dp-size", default="1250x1000", show_default=True, help="Dual-pixel size, W x H."
    )
    @click.option("--device", default="cpu", show_default=True)
    @click.option("--steps", default=5, show_default=True)
    @click.option(
        "--variant",
        default="du2net",
        show_default=True,
        type=click.Choice(["du2net", "dc-only", "rgb-refine"]),
    )
    def train_cmd(size, dp_size, device, steps, variant):
        """Du2Net training step time (forward + backward + Adam, batch 1)."""
        w, h = (int(x) for x in size.lower().split("x"))
        dw, dh = (int(x) for x in dp_size.lower().split("x"))
        click.echo(json.dumps(bench_train(w, h, dw, dh, device, steps, variant)))

    logging.basicConfig(level=logging.INFO, format="%(levelname)s %(name)s: %(message)s")
    for noisy in ("distributed", "dask", "tornado", "bokeh"):
        logging.getLogger(noisy).setLevel(logging.ERROR)
    return cli.main(args=argv, prog_name="rigdata bench", standalone_mode=True)


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
