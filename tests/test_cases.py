# ruff: noqa: E501 - one case a line: the table reads as a table
"""The project's case list of hostile and careless use (issues 11 and 23), as a table: each row
is a command line on a fresh tiny capture (seed 77, its truth calibration, the ``tiny``
calibrated pipeline), the exit code it must give, a fragment its message must contain, and
what it must leave untouched. Every command runs through the real CLI (in process).

    RIGDATA_CASES_TABLE=cases.md python3 -m pytest tests/test_cases.py

also writes the table (case, command, exit, first message line, others' files untouched) to
``cases.md``; the closing notes of issues 11 and 23 quote it.
"""

from __future__ import annotations

import asyncio
import json
import os
import shutil
import socket
import struct
import tarfile
import threading
import time
import zlib
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

import pytest
from click.testing import CliRunner

from rigdata.cli import main
from rigdata.io.files import sha256_file
from rigdata.io.images import read_png, write_png
from rigdata.io.jsonio import read_json, write_json
from tests.pipelines import TINY_CALIBRATED

torch = pytest.importorskip("torch")
ROWS: list[tuple[str, str, str, str, str]] = []


@dataclass
class Env:
    """The shared inputs (never changed by a case; a case copies what it changes) and the
    case's own folder ``t``."""

    root: Path
    cap: Path
    other: Path
    pipe: Path
    work: Path
    shards: Path
    ck: Path
    t: Path = None

    def copy(self, src: Path, name: str) -> Path:
        dst = self.t / name
        shutil.copytree(src, dst, symlinks=True)
        return dst

    def variant(self, name: str, edit: Callable[[Path, dict], None]) -> Path:
        """A copy of the capture with its manifest edited by ``edit(folder, manifest)``."""
        d = self.copy(self.cap, name)
        m = read_json(d / "capture.json")
        edit(d, m)
        write_json(d / "capture.json", m)
        return d


@dataclass
class Case:
    name: str
    args: Callable[[Env], list]  # builds what the case needs, returns the command line
    exit: int
    says: str  # a fragment of the output
    keeps: Callable[[Env], bool] | None = None  # others' files untouched
    root: bool = False  # needs root (tmpfs mounts)


def png_header(w: int, h: int) -> bytes:
    """A PNG whose header says ``w`` x ``h`` (a decompression bomb's shape), with a tiny IDAT."""

    def chunk(k: bytes, d: bytes) -> bytes:
        return struct.pack(">I", len(d)) + k + d + struct.pack(">I", zlib.crc32(k + d))

    return (
        b"\x89PNG\r\n\x1a\n"
        + chunk(b"IHDR", struct.pack(">IIBBBBB", w, h, 8, 2, 0, 0, 0))
        + chunk(b"IDAT", zlib.compress(b"\0" * 64))
        + chunk(b"IEND", b"")
    )


def reseal(env: Env, name: str, rename=None, replace=None, add=None, keys=None) -> Path:
    """A copy of the shards with its first shard's members renamed, replaced or added to, the
    index's sha256 and size fixed (a crafted shard that passes the checksum)."""
    d = env.copy(env.shards, name)
    idx = read_json(d / "index.json")
    sh = d / idx["shards"][0]["name"]
    with tarfile.open(sh) as t:
        members = [(m, t.extractfile(m).read()) for m in t]
    with tarfile.open(sh, "w") as t:
        for m, data in members:
            if rename:
                m.name = rename(m.name)
            if replace and m.name.endswith(replace[0]):
                data = replace[1]
                m.size = len(data)
            t.addfile(m, __import__("io").BytesIO(data))
        if add is not None:
            t.addfile(add[0], __import__("io").BytesIO(add[1]) if add[1] is not None else None)
    idx["shards"][0]["sha256"], idx["shards"][0]["bytes"] = sha256_file(sh), sh.stat().st_size
    if keys is not None:
        idx["shards"][0]["keys"] = keys
    write_json(d / "index.json", idx)
    return d


def key(env: Env) -> str:
    return read_json(env.shards / "index.json")["shards"][0]["keys"][0]


def mine(env: Env, rel: str, text: str = "mine") -> Path:
    p = env.t / rel
    p.parent.mkdir(parents=True, exist_ok=True)
    p.write_text(text)
    return p


def still(env: Env, rel: str, text: str = "mine") -> bool:
    return (env.t / rel).read_text() == text


def checkpoint_edit(env: Env, name: str, edit) -> Path:
    ck = torch.load(env.ck, weights_only=True)
    edit(ck)
    d = env.t / name
    d.mkdir()
    torch.save(ck, d / "checkpoint.pt")
    return d / "checkpoint.pt"


def nan_weights(ck):
    for t in ck["model"].values():
        if t.is_floating_point():
            t.fill_(float("nan"))


def one_shape_off(ck):
    name = next(k for k, t in ck["model"].items() if t.ndim == 4)
    ck["model"][name] = torch.zeros(1, 1, 1, 1)


class Scheduler:
    """A real Dask scheduler on loopback with no workers."""

    def __enter__(self):
        from distributed import Scheduler as DaskScheduler

        self.box, self.stop = {}, threading.Event()

        async def serve():
            s = await DaskScheduler(host="127.0.0.1", port=0, dashboard=False)
            self.box["addr"] = s.address
            while not self.stop.is_set():
                await asyncio.sleep(0.1)
            await s.close()

        self.th = threading.Thread(target=lambda: asyncio.run(serve()), daemon=True)
        self.th.start()
        for _ in range(200):
            if "addr" in self.box:
                break
            time.sleep(0.05)
        return self.box["addr"]

    def __exit__(self, *exc):
        self.stop.set()
        self.th.join(10)


def silent_peer(env: Env) -> str:
    """A loopback peer that accepts and never answers (closed at the session's end)."""
    s = socket.socket()
    s.bind(("127.0.0.1", 0))
    s.listen()
    env.__dict__.setdefault("_sockets", []).append(s)
    return f"tcp://127.0.0.1:{s.getsockname()[1]}"


def set_args(env: Env, *sets: str) -> list:
    args = ["build-gt", env.cap, "-o", env.t / "w", "--pipeline", env.pipe]
    for s in sets:
        args += ["--set", s]
    return args


def edited_image(env: Env) -> list:
    c = env.copy(env.cap, "cap")
    img = read_png(c / "images/p2_wide.png")
    img[:8, :8] = 255 - img[:8, :8]
    write_png(c / "images/p2_wide.png", img)
    return ["rectify", env.copy(env.work, "w"), "--capture", c, "--pipeline", env.pipe]


def fifo_manifest(env: Env) -> list:
    c = env.copy(env.cap, "cap")
    (c / "capture.json").unlink()
    os.mkfifo(c / "capture.json")
    return ["validate", c]


def linked(env: Env, src: Path, name: str, rel: str, target: str) -> Path:
    d = env.copy(src, name)
    (d / rel).unlink()
    (d / rel).symlink_to(target)
    return d


def with_dp_scale(d: Path, m: dict) -> None:
    next(v for v in m["views"] if "dual_pixel" in v)["dual_pixel"]["to_image"]["scale"] = [
        1e-308
    ] * 2


def two_wide(d: Path, m: dict) -> None:
    next(v for v in m["views"] if v["camera"] == "tele")["camera"] = "wide"


def link_out(env: Env) -> Callable[[Path, dict], None]:
    def edit(d: Path, m: dict) -> None:
        shutil.copy(d / "images/p0_wide.png", env.t / "outside.png")
        (d / "images/p0_wide.png").unlink()
        (d / "images/p0_wide.png").symlink_to(env.t / "outside.png")

    return edit


def stale_mvs(env: Env) -> list:
    w = env.copy(env.work, "w")
    rec = read_json(w / "mvs/stage.json")
    rec["outputs"] = {
        k: "0" * 64 if k.endswith("depth_p2_wide.exr") else v for k, v in rec["outputs"].items()
    }
    write_json(w / "mvs/stage.json", rec)
    return ["pack", w, "-o", env.t / "s"]


def full_disk(env: Env, args: Callable[[Path], list]) -> list:
    import subprocess

    full = env.t / "full"
    full.mkdir()
    if subprocess.run(["mount", "-t", "tmpfs", "-o", "size=400k", "tmpfs", str(full)]).returncode:
        pytest.skip("tmpfs mount refused here")
    env.__dict__.setdefault("_mounts", []).append(full)
    return args(full)


CASES: list[Case] = [
    # ---- rule 1: writes and deletions only inside rigdata's outputs
    Case(
        "pack -o a folder with a user's files",
        lambda e: (mine(e, "thesis/ch1.tex"), ["pack", e.work, "-o", e.t / "thesis"])[1],
        2,
        "not a rigdata shards folder",
        lambda e: still(e, "thesis/ch1.tex"),
    ),
    Case(
        "pack -o the work folder itself",
        lambda e: ["pack", e.work, "-o", e.work],
        2,
        "would replace the work folder",
    ),
    Case(
        "run -o a folder with a user's files",
        lambda e: (
            mine(e, "home/.bashrc.tmp.1"),
            ["run", "--pipeline", e.pipe, e.cap, "-o", e.t / "home"],
        )[1],
        2,
        "not a rigdata run folder",
        lambda e: still(e, "home/.bashrc.tmp.1"),
    ),
    Case(
        "build-gt -o a folder with a user's files",
        lambda e: (
            mine(e, "proj/notes.txt"),
            ["build-gt", e.cap, "-o", e.t / "proj", "--pipeline", e.pipe],
        )[1],
        2,
        "not a rigdata work folder",
        lambda e: still(e, "proj/notes.txt"),
    ),
    Case(
        "build-gt -o the capture folder",
        lambda e: ["build-gt", e.cap, "-o", e.cap, "--pipeline", e.pipe],
        2,
        "not a rigdata work folder",
    ),
    Case(
        "a shard whose member keys are absolute paths: verify",
        lambda e: [
            "verify",
            reseal(
                e, "s", rename=lambda n: n.replace(key(e), f"{e.t}/evil", 1), keys=[f"{e.t}/evil"]
            ),
        ],
        2,
        "does not match",
    ),
    Case(
        "... evaluate --prediction-dir",
        lambda e: [
            "evaluate",
            "--checkpoint",
            e.ck,
            reseal(
                e, "s", rename=lambda n: n.replace(key(e), f"{e.t}/evil", 1), keys=[f"{e.t}/evil"]
            ),
            "--split",
            "train",
            "--prediction-dir",
            e.t / "pred",
        ],
        2,
        "invalid shard index",
        lambda e: not (e.t / "evil.exr").exists(),
    ),
    Case(
        "bench gt --label ../dataset",
        lambda e: (
            mine(e, "dataset/x"),
            [
                "bench",
                "gt",
                "--out",
                e.t / "B",
                "--seeds",
                "1",
                "--preset",
                "tiny",
                "--label",
                "../dataset",
            ],
        )[1],
        2,
        "not a plain name",
        lambda e: still(e, "dataset/x"),
    ),
    Case(
        "bench gt --label an absolute path",
        lambda e: (
            mine(e, "dataset/x"),
            [
                "bench",
                "gt",
                "--out",
                e.t / "B",
                "--seeds",
                "1",
                "--preset",
                "tiny",
                "--label",
                str(e.t / "dataset"),
            ],
        )[1],
        2,
        "not a plain name",
        lambda e: still(e, "dataset/x"),
    ),
    Case(
        "train-reference --out a folder with a user's config.json",
        lambda e: (
            mine(e, "u/config.json"),
            ["train-reference", e.shards, "--out", e.t / "u", "--steps", "1"],
        )[1],
        2,
        "not a rigdata train-run folder",
        lambda e: still(e, "u/config.json"),
    ),
    Case(
        "build-gt -o d with d/logs/sfm-colmap.log a user's file",
        lambda e: (mine(e, "d/logs/sfm-colmap.log"), ["sfm", e.cap, "-o", e.t / "d"])[1],
        2,
        "logs",
        lambda e: still(e, "d/logs/sfm-colmap.log"),
    ),
    Case(
        "pack --force with a user's README.md in the shard folder",
        lambda e: (
            e.copy(e.shards, "s"),
            mine(e, "s/README.md"),
            ["pack", e.work, "-o", e.t / "s", "--force"],
        )[2],
        2,
        "README.md",
        lambda e: still(e, "s/README.md"),
    ),
    Case(
        "occlusion --force with a user's file in WORK/occlusion/",
        lambda e: (
            e.copy(e.work, "w"),
            mine(e, "w/occlusion/notes.txt"),
            ["occlusion", e.t / "w", "--force", "--pipeline", e.pipe],
        )[2],
        2,
        "notes.txt",
        lambda e: still(e, "w/occlusion/notes.txt"),
    ),
    Case(
        "simulate again over a capture holding a user's file",
        lambda e: (
            shutil.copytree(e.cap.parent, e.t / "caps"),
            mine(e, f"caps/{e.cap.name}/my.json"),
            ["simulate", e.t / "caps", "-n", "1", "-s", "77", "-p", "tiny"],
        )[2],
        2,
        "my.json",
        lambda e: still(e, f"caps/{e.cap.name}/my.json"),
    ),
    Case(
        "evaluate --out the checkpoint",
        lambda e: ["evaluate", "--checkpoint", e.ck, e.shards, "--split", "train", "--out", e.ck],
        2,
        "checkpoint itself",
    ),
    Case(
        "evaluate --out a user's JSON file",
        lambda e: (
            mine(e, "r.json", "{}"),
            [
                "evaluate",
                "--checkpoint",
                e.ck,
                e.shards,
                "--split",
                "train",
                "--out",
                e.t / "r.json",
            ],
        )[1],
        2,
        "not a report rigdata wrote",
        lambda e: still(e, "r.json", "{}"),
    ),
    Case(
        "pack -o a link to another folder",
        lambda e: (
            (e.t / "real").mkdir(),
            (e.t / "link").symlink_to(e.t / "real"),
            ["pack", e.work, "-o", e.t / "link"],
        )[2],
        2,
        "is a link",
    ),
    Case(
        "bench real with its work folder a link",
        lambda e: (
            (e.t / "B").mkdir(),
            (e.t / "B/.rigdata-output").write_text('{"kind": "bench-real"}'),
            mine(e, "else/precious"),
            (e.t / "B/work").symlink_to(e.t / "else"),
            ["bench", "real", "--out", e.t / "B"],
        )[4],
        2,
        "did not write",
        lambda e: still(e, "else/precious"),
    ),
    # ---- rule 2: provenance
    Case(
        "rectify W --capture OTHER --force",
        lambda e: [
            "rectify",
            e.copy(e.work, "w"),
            "--capture",
            e.other,
            "--force",
            "--pipeline",
            e.pipe,
        ],
        2,
        "was built from capture",
    ),
    Case("an image edited after the build, then rectify", edited_image, 2, "images/p2_wide.png"),
    Case(
        "pack after an earlier stage's output changed (mvs record)", stale_mvs, 2, "nothing to pack"
    ),
    Case("pack w0 w0", lambda e: ["pack", e.work, e.work, "-o", e.t / "s"], 2, "given twice"),
    Case(
        "two work folders with one capture id",
        lambda e: ["pack", e.work, e.copy(e.work, "w2"), "-o", e.t / "s"],
        2,
        "shares its capture id",
    ),
    Case(
        "audit W --truth OTHER/truth",
        lambda e: ["audit", e.work, "--truth", e.other / "truth"],
        2,
        "the truth is of capture",
    ),
    Case(
        "another capture's calibration",
        lambda e: (lambda d: ["build-gt", e.cap, "-o", e.t / "w", "--calibration", d])(
            _other_calibration(e)
        ),
        2,
        "capture",
    ),
    # ---- rule 3: bounded reading
    Case(
        "a 30000x30000 decompression-bomb PNG as a view",
        lambda e: (
            lambda c: (
                (c / "images/p0_wide.png").write_bytes(png_header(30000, 30000)),
                ["validate", c],
            )[1]
        )(e.copy(e.cap, "c")),
        2,
        "30000x30000",
    ),
    Case(
        "a 100000x100000 decompression-bomb PNG as a view",
        lambda e: (
            lambda c: (
                (c / "images/p0_wide.png").write_bytes(png_header(100000, 100000)),
                ["validate", c],
            )[1]
        )(e.copy(e.cap, "c")),
        2,
        "100000x100000",
    ),
    Case(
        "--calibration /dev/zero",
        lambda e: ["build-gt", e.cap, "-o", e.t / "w", "--calibration", "/dev/zero"],
        2,
        "is a device",
    ),
    Case(
        "capture.json a link to /dev/zero",
        lambda e: ["validate", linked(e, e.cap, "c", "capture.json", "/dev/zero")],
        2,
        "is a device",
    ),
    Case("capture.json a FIFO", fifo_manifest, 2, "FIFO"),
    Case(
        "a pipeline file that is /dev/zero",
        lambda e: ["build-gt", e.cap, "-o", e.t / "w", "--pipeline", "/dev/zero"],
        2,
        "is a device",
    ),
    Case(
        "a binary pipeline file",
        lambda e: (
            (e.t / "b.toml").write_bytes(b"\x89PNG\r\n\x1a\n\x00\xff\xfe"),
            ["build-gt", e.cap, "-o", e.t / "w", "--pipeline", e.t / "b.toml"],
        )[1],
        2,
        "not a text file",
    ),
    Case(
        "a manifest with 60,000 views",
        lambda e: ["validate", e.variant("c", lambda d, m: m.update(views=m["views"] * 6000))],
        2,
        "at most 64",
    ),
    Case(
        "a JSON calibration nested 100,000 deep",
        lambda e: (
            (e.t / "deep.json").write_text("[" * 100000 + "]" * 100000),
            ["build-gt", e.cap, "-o", e.t / "w", "--calibration", e.t / "deep.json"],
        )[1],
        2,
        "nested deeper",
    ),
    Case(
        "a shard with a 30000x30000 left.png (checksum fixed): verify",
        lambda e: ["verify", reseal(e, "s", replace=(".left.png", png_header(30000, 30000)))],
        2,
        "30000",
    ),
    Case(
        "... evaluate",
        lambda e: [
            "evaluate",
            "--checkpoint",
            e.ck,
            reseal(e, "s", replace=(".left.png", png_header(30000, 30000))),
            "--split",
            "train",
        ],
        2,
        "30000",
    ),
    Case(
        "a dual-pixel to_image.scale of 1e-308",
        lambda e: ["validate", e.variant("c", with_dp_scale)],
        2,
        "scale",
    ),
    Case(
        "verify: a symlink member",
        lambda e: ["verify", reseal(e, "s", add=(_symlink_member(e), None))],
        2,
        "not a regular file",
    ),
    Case(
        "train on a resealed shard with unexpected members",
        lambda e: [
            "train-reference",
            reseal(e, "s", add=(_extra_member(e), b"abc")),
            "--out",
            e.t / "run",
            "--steps",
            "1",
        ],
        2,
        "unexpected members",
    ),
    # ---- rule 4: bounded settings
    Case(
        "--set mvs.width=16384 --set mvs.height=16384",
        lambda e: set_args(e, "mvs.width=16384", "mvs.height=16384"),
        2,
        "mvs.width",
    ),
    Case(
        "--set mvs.sigma_spatial=0.0001",
        lambda e: set_args(e, "mvs.sigma_spatial=0.0001"),
        2,
        "mvs.sigma_spatial",
    ),
    Case(
        "--set mvs.grid_oversample=100000",
        lambda e: set_args(e, "mvs.grid_oversample=100000"),
        2,
        "mvs.grid_oversample",
    ),
    Case(
        "--set mvs.zncc_window=100001",
        lambda e: set_args(e, "mvs.zncc_window=100001"),
        2,
        "mvs.zncc_window",
    ),
    Case(
        "--set mvs.sigma_range=1e-9",
        lambda e: set_args(e, "mvs.sigma_range=1e-9"),
        2,
        "mvs.sigma_range",
    ),
    Case(
        "--set confidence.edge_band_px=1000000000",
        lambda e: set_args(e, "confidence.edge_band_px=1000000000"),
        2,
        "confidence.edge_band_px",
    ),
    Case(
        "--set rectify.focal_scale=200",
        lambda e: set_args(e, "rectify.focal_scale=200"),
        2,
        "rectify.focal_scale",
    ),
    Case(
        "--set mvs.width=4000 --set mvs.height=3000 (over the memory budget)",
        lambda e: set_args(e, "mvs.width=4000", "mvs.height=3000"),
        2,
        "estimated to need",
    ),
    Case(
        "--set mvs.near_m=5 --set mvs.far_m=1",
        lambda e: set_args(e, "mvs.near_m=5", "mvs.far_m=1"),
        2,
        "mvs.near_m",
    ),
    Case("--set mvs.num_planes=1", lambda e: set_args(e, "mvs.num_planes=1"), 2, "mvs.num_planes"),
    Case("--set mvs.near_m=nan", lambda e: set_args(e, "mvs.near_m=nan"), 2, "finite"),
    Case(
        "--set occlusion.delta_px=-1",
        lambda e: set_args(e, "occlusion.delta_px=-1"),
        2,
        "occlusion.delta_px",
    ),
    Case(
        "run --workers 1000",
        lambda e: ["run", "--pipeline", e.pipe, e.cap, "-o", e.t / "r", "--workers", "1000"],
        2,
        "--workers 1000",
    ),
    Case(
        "run --native-threads 100000",
        lambda e: [
            "run",
            "--pipeline",
            e.pipe,
            e.cap,
            "-o",
            e.t / "r",
            "--native-threads",
            "100000",
        ],
        2,
        "--native-threads",
    ),
    # ---- rule 5: every wait bounded
    Case(
        "run --scheduler to a peer that accepts and never answers",
        lambda e: [
            "run",
            "--pipeline",
            e.pipe,
            e.cap,
            "-o",
            e.t / "r",
            "--scheduler",
            silent_peer(e),
            "--connect-timeout",
            "3",
        ],
        2,
        "within 3 s",
    ),
    Case("run --scheduler to a Dask scheduler with no workers", "scheduler", 2, "has no workers"),
    # ---- rule 6: not numbers
    Case(
        "a checkpoint whose weights are all NaN: evaluate",
        lambda e: [
            "evaluate",
            "--checkpoint",
            checkpoint_edit(e, "nan", nan_weights),
            e.shards,
            "--split",
            "train",
        ],
        2,
        "NaN",
    ),
    Case(
        "a calibration with every camera at one pose",
        lambda e: ["build-gt", e.cap, "-o", e.t / "w", "--calibration", _one_pose(e)],
        2,
        "no baseline",
    ),
    # ---- internal errors -> clear messages
    Case(
        "a checkpoint whose variant was edited",
        lambda e: [
            "evaluate",
            "--checkpoint",
            checkpoint_edit(e, "v", lambda c: c.update(variant="du2net")),
            e.shards,
            "--split",
            "train",
        ],
        2,
        "do not fit",
    ),
    Case(
        "a checkpoint with a tensor shape edited",
        lambda e: [
            "evaluate",
            "--checkpoint",
            checkpoint_edit(e, "sh", one_shape_off),
            e.shards,
            "--split",
            "train",
        ],
        2,
        "do not fit",
    ),
    Case(
        "a crafted pickle as the checkpoint",
        lambda e: ["evaluate", "--checkpoint", _exploit(e), e.shards],
        2,
        "not a rigdata checkpoint",
        lambda e: not (e.t / "PWNED").exists(),
    ),
    Case(
        "evaluate --device tpu",
        lambda e: [
            "evaluate",
            "--checkpoint",
            e.ck,
            e.shards,
            "--split",
            "train",
            "--device",
            "tpu",
        ],
        2,
        "--device tpu",
    ),
    Case(
        "--eval-every with no test split",
        lambda e: [
            "train-reference",
            e.shards,
            "--out",
            e.t / "run",
            "--steps",
            "50",
            "--eval-every",
            "10",
            "--variant",
            "dc-only",
        ],
        2,
        "no test split",
    ),
    Case(
        "a corrupt log.jsonl on --resume",
        lambda e: (
            lambda run: (
                open(run / "log.jsonl", "a").write('{"step": 3, "total": "x"\n\x00garbage\n'),
                [
                    "train-reference",
                    e.shards,
                    "--out",
                    run,
                    "--steps",
                    "2",
                    "--variant",
                    "dc-only",
                    "--resume",
                ],
            )[1]
        )(e.copy(e.ck.parent, "run")),
        0,
        "step 2/2",
    ),
    Case(
        "validate: one image file for two views",
        lambda e: [
            "validate",
            e.variant("c", lambda d, m: m["views"][1].update(image=m["views"][0]["image"])),
        ],
        2,
        "same file",
    ),
    Case(
        "validate: two wide views on one phone",
        lambda e: ["validate", e.variant("c", two_wide)],
        2,
        "more than one wide",
    ),
    Case(
        "validate: a link out of the capture",
        lambda e: ["validate", e.variant("c", link_out(e))],
        2,
        "outside the capture",
    ),
    Case(
        "validate: a capture id ending in a newline",
        lambda e: [
            "validate",
            e.variant("c", lambda d, m: m.update(capture_id=m["capture_id"] + "\n")),
        ],
        2,
        "capture_id",
    ),
    Case(
        "a full disk during pack",
        lambda e: full_disk(e, lambda f: ["pack", e.work, "-o", f / "s"]),
        2,
        "no space left",
        root=True,
    ),
    Case(
        "a full disk during a checkpoint",
        lambda e: full_disk(
            e,
            lambda f: [
                "train-reference",
                e.shards,
                "--out",
                f / "run",
                "--steps",
                "1",
                "--variant",
                "dc-only",
            ],
        ),
        2,
        "checkpoint",
        root=True,
    ),
]


def _other_calibration(e: Env) -> Path:
    doc = read_json(e.cap / "calibration.json")
    doc["capture_id"] = "sim-tiny-s99-0000"
    write_json(e.t / "other.json", doc)
    return e.t / "other.json"


def _one_pose(e: Env) -> Path:
    doc = read_json(e.cap / "calibration.json")
    first = next(iter(doc["views"].values()))["cam_from_world"]
    for v in doc["views"].values():
        v["cam_from_world"] = json.loads(json.dumps(first))
    write_json(e.t / "one.json", doc)
    return e.t / "one.json"


def _symlink_member(e: Env) -> tarfile.TarInfo:
    m = tarfile.TarInfo(f"{key(e)}.evil.png")
    m.type, m.linkname = tarfile.SYMTYPE, "/etc/passwd"
    return m


def _extra_member(e: Env) -> tarfile.TarInfo:
    m = tarfile.TarInfo(f"{key(e)}.extra.bin")
    m.size = 3
    return m


def _exploit(e: Env) -> Path:
    class Exploit:
        def __reduce__(self):
            return (os.system, (f"touch {e.t / 'PWNED'}",))

    (e.t / "x").mkdir()
    torch.save({"format": "rigdata-du2net-1", "x": Exploit()}, e.t / "x/checkpoint.pt")
    return e.t / "x/checkpoint.pt"


@pytest.fixture(scope="module")
def env(tmp_path_factory) -> Env:
    from rigdata.sim import simulate as sim

    root = tmp_path_factory.mktemp("cases")
    cap = sim.run(root / "caps", count=1, seed=77, preset="tiny", progress=False)[0]
    shutil.copy(cap / "truth/calibration.json", cap / "calibration.json")
    other = root / "other" / "sim-tiny-s78-0000"
    shutil.copytree(cap, other)
    for f in ("capture.json", "truth/calibration.json", "calibration.json"):
        d = read_json(other / f)
        d["capture_id"] = "sim-tiny-s78-0000"
        write_json(other / f, d)
    pipe = root / "pipe.toml"
    pipe.write_text(TINY_CALIBRATED.format(test_fraction=0.0))
    work = root / "w"
    for args in (
        ["build-gt", cap, "-o", work, "--pipeline", pipe],
        ["rectify", work, "--pipeline", pipe],
        ["occlusion", work, "--pipeline", pipe],
        ["pack", work, "-o", root / "s", "--pipeline", pipe],
        [
            "train-reference",
            root / "s",
            "--out",
            root / "run",
            "--steps",
            "1",
            "--variant",
            "dc-only",
        ],
    ):
        r = CliRunner().invoke(main, ["-q", *map(str, args)])
        assert r.exit_code == 0, r.output
    e = Env(root, cap, other, pipe, work, root / "s", root / "run/checkpoint.pt")
    yield e
    for s in e.__dict__.get("_sockets", []):
        s.close()
    table = os.environ.get("RIGDATA_CASES_TABLE")
    if table:
        lines = [
            "| case | command | exit | first message line | others' files untouched |",
            "| --- | --- | --- | --- | --- |",
        ]
        lines += ["| " + " | ".join(r) + " |" for r in ROWS]
        Path(table).write_text("\n".join(lines) + "\n")


@pytest.mark.parametrize("case", CASES, ids=[c.name for c in CASES])
def test_case(env: Env, case: Case, tmp_path):
    if case.root and os.geteuid() != 0:
        pytest.skip("needs root (a tmpfs mount)")
    env.t = tmp_path
    try:
        if case.args == "scheduler":
            with Scheduler() as addr:
                args = [
                    "run",
                    "--pipeline",
                    env.pipe,
                    env.cap,
                    "-o",
                    tmp_path / "r",
                    "--scheduler",
                    addr,
                    "--worker-timeout",
                    "3",
                ]
                r = CliRunner().invoke(main, ["-q", *map(str, args)])
        else:
            args = case.args(env)
            r = CliRunner().invoke(main, ["-q", *map(str, args)])
        out = r.output
        lines = [ln for ln in out.splitlines() if ln.strip()]
        first = next(
            (ln for ln in lines if ln.startswith(("error", "internal error"))),
            lines[0] if lines else "",
        )
        kept = "n/a" if case.keeps is None else ("yes" if case.keeps(env) else "NO")
        cmd = "rigdata " + " ".join(
            str(a).replace(str(env.root), "…").replace(str(tmp_path), "T") for a in args
        )
        ROWS.append(
            (
                case.name,
                f"`{cmd[:160]}`",
                str(r.exit_code),
                first.replace(str(tmp_path), "T")
                .replace(str(env.root), "…")
                .replace("|", "\\|")[:200],
                kept,
            )
        )
        assert "Traceback" not in out and "internal error" not in out, out
        assert r.exit_code == case.exit, out
        assert case.says in out, out
        assert kept != "NO", f"{case.name}: others' files were touched"
    finally:
        import gc
        import subprocess

        gc.collect()  # a writer that a failed write left open would hold the mount busy
        for m in env.__dict__.pop("_mounts", []):
            if subprocess.run(["umount", str(m)], capture_output=True).returncode:
                subprocess.run(
                    ["umount", "-l", str(m)], capture_output=True
                )  # detach it all the same
