#!/usr/bin/env python3
"""Every case of issue 11 ("a 3,600-capture build that loses nothing"), run through the real
``rigdata`` command line on a simulated ``tiny`` capture. Prints a Markdown table: the case,
the command, the exit code and the first line rigdata printed (errors first), and whether
the files that were not rigdata's are untouched.

    python3 scripts/reliability_cases.py [--keep DIR]

Needs about a minute on 2 cores. Read-only and full-disk cases need root (tmpfs mounts);
they are marked "skipped" otherwise.
"""

from __future__ import annotations

import argparse
import copy
import http.server
import json
import os
import shutil
import socket
import subprocess
import sys
import tarfile
import tempfile
import threading
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
ROWS: list[tuple[str, str, str, str, str]] = []


def rigdata(*args: str, cwd: Path | None = None, timeout: float = 300) -> tuple[int, str]:
    p = subprocess.run(
        [sys.executable, "-m", "rigdata.cli", "-q", *args],
        capture_output=True,
        text=True,
        cwd=cwd,
        timeout=timeout,
    )
    lines = [ln for ln in (p.stderr + "\n" + p.stdout).splitlines() if ln.strip()]
    first = next(
        (ln for ln in lines if ln.startswith(("error", "internal error", "Traceback"))),
        lines[0] if lines else "",
    )
    return p.returncode, first


def row(
    case: str, args: list[str], untouched: str = "n/a", show: list[str] | None = None, **kw
) -> int:
    rc, first = rigdata(*args, **kw)
    ROWS.append(
        (
            case,
            "rigdata " + " ".join(show or args),
            str(rc),
            first.replace("|", "\\|")[:220],
            untouched,
        )
    )
    return rc


def snapshot(root: Path) -> dict[str, bytes]:
    return {
        p.relative_to(root).as_posix(): p.read_bytes()
        for p in sorted(root.rglob("*"))
        if p.is_file()
    }


def short(p: Path, base: Path) -> str:
    try:
        return str(p.relative_to(base))
    except ValueError:
        return str(p)


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument(
        "--keep",
        type=Path,
        default=None,
        help="Work here and keep it (default: a temporary folder).",
    )
    ap.add_argument(
        "--only",
        choices=["issue11", "issue23"],
        default=None,
        help="Run only one campaign's cases (default: both).",
    )
    a = ap.parse_args()
    base = a.keep or Path(tempfile.mkdtemp(prefix="rigdata-cases-"))
    base.mkdir(parents=True, exist_ok=True)
    os.chdir(base)
    sys.path.insert(0, str(ROOT))
    if a.only == "issue23":
        issue23_cases(base)
        return report(base)
    from rigdata.sim import simulate as sim

    cap = sim.run(base / "caps", count=1, seed=11, preset="tiny", progress=False)[0]
    shutil.copy(cap / "truth/calibration.json", cap / "calibration.json")
    pipe = base / "pipe.toml"
    from tests.pipelines import TINY_CALIBRATED

    pipe.write_text(TINY_CALIBRATED.format(test_fraction=0.5))
    c, P = short(cap, base), short(pipe, base)
    # a finished work folder to pack
    assert rigdata("build-gt", c, "-o", "w", "--pipeline", P)[0] == 0
    assert rigdata("rectify", "w", "--pipeline", P)[0] == 0
    assert rigdata("occlusion-mask", "w", "--pipeline", P)[0] == 0

    # ---- user data
    thesis = base / "thesis"
    thesis.mkdir()
    (thesis / "thesis.tex").write_text("years of work")
    before = snapshot(thesis)
    row("pack -o a folder with a user's files", ["pack", "w", "-o", "thesis"])
    ROWS[-1] = ROWS[-1][:4] + ("yes" if snapshot(thesis) == before else "NO",)
    before = snapshot(base / "w")
    row("pack -o the work folder itself", ["pack", "w", "-o", "w"])
    ROWS[-1] = ROWS[-1][:4] + ("yes" if snapshot(base / "w") == before else "NO",)
    home = base / "home"
    home.mkdir()
    (home / ".bashrc.tmp.1").write_text("mine")
    row("run -o a folder with a user's files", ["run", P, c, "-o", "home"])
    ROWS[-1] = ROWS[-1][:4] + ("yes" if snapshot(home) == {".bashrc.tmp.1": b"mine"} else "NO",)
    assert rigdata("run", P, c, "-o", "out")[0] == 0
    mine = {"work/.x.tmp.y": b"1", "work/notes/.a.tmp-b": b"2", ".c.old-d": b"3"}
    for rel, data in mine.items():
        (base / "out" / rel).parent.mkdir(parents=True, exist_ok=True)
        (base / "out" / rel).write_bytes(data)
    row(
        "run -o OUT holding user files named .*.tmp.*, .*.tmp-*, .*.old-*",
        ["run", P, c, "-o", "out"],
    )
    ok = all((base / "out" / r).read_bytes() == d for r, d in mine.items())
    ROWS[-1] = ROWS[-1][:4] + ("yes" if ok else "NO",)

    # ---- checkpoints
    import pickle

    import torch

    class Exploit:
        def __reduce__(self):
            return (os.system, (f"touch {base / 'PWNED'}",))

    (base / "run").mkdir()
    torch.save({"format": "rigdata-du2net-1", "x": Exploit()}, base / "run/checkpoint.pt")
    (base / "raw.pt").write_bytes(pickle.dumps(Exploit()))
    row(
        "evaluate --checkpoint a crafted pickle",
        ["evaluate", "--checkpoint", "run/checkpoint.pt", "out/shards"],
    )
    ROWS[-1] = ROWS[-1][:4] + (
        "yes (no code ran)" if not (base / "PWNED").exists() else "NO: code ran",
    )
    row(
        "train-reference --resume with a crafted checkpoint",
        ["train-reference", "out/shards", "--out", "run", "--resume"],
    )
    ROWS[-1] = ROWS[-1][:4] + (
        "yes (no code ran)" if not (base / "PWNED").exists() else "NO: code ran",
    )

    # ---- network peers
    silent = socket.socket()
    silent.bind(("127.0.0.1", 0))
    silent.listen()
    hs = http.server.ThreadingHTTPServer(("127.0.0.1", 0), http.server.SimpleHTTPRequestHandler)
    threading.Thread(target=hs.serve_forever, daemon=True).start()
    row(
        "--scheduler to a peer that accepts and never answers",
        [
            "run",
            P,
            c,
            "-o",
            "out2",
            "--scheduler",
            f"tcp://127.0.0.1:{silent.getsockname()[1]}",
            "--connect-timeout",
            "5",
        ],
    )
    row(
        "--scheduler to an HTTP server",
        [
            "run",
            P,
            c,
            "-o",
            "out3",
            "--scheduler",
            f"tcp://127.0.0.1:{hs.server_address[1]}",
            "--connect-timeout",
            "5",
        ],
    )
    hs.shutdown()
    silent.close()

    # ---- calibrations and settings
    doc = json.loads((cap / "calibration.json").read_text())
    one = copy.deepcopy(doc)
    for v in one["views"].values():
        v["cam_from_world"] = copy.deepcopy(doc["views"]["p2_wide"]["cam_from_world"])
    (base / "one-pose.json").write_text(json.dumps(one))
    row(
        "a calibration with every camera at one pose",
        ["build-gt", c, "-o", "w1", "--calibration", "one-pose.json"],
    )
    other = copy.deepcopy(doc)
    other["capture_id"] = "sim-tiny-s99-0000"
    (base / "other.json").write_text(json.dumps(other))
    row("another capture's calibration", ["build-gt", c, "-o", "w2", "--calibration", "other.json"])
    for sets in (
        ["mvs.near_m=5", "mvs.far_m=1"],
        ["mvs.num_planes=1"],
        ["mvs.num_planes=0"],
        ["mvs.num_planes=-3"],
        ["confidence.sigma_px=0"],
        ["occlusion.delta_px=-1"],
        ["mvs.near_m=0"],
        ["mvs.sigma_spatial=0"],
        ["mvs.near_m=nan"],
        ["rectify.width=-5", "rectify.height=100"],
    ):
        args = ["build-gt", c, "-o", "w3", "--calibration", f"{c}/calibration.json"]
        for s in sets:
            args += ["--set", s]
        row(" ".join(f"--set {s}" for s in sets), args)
    (base / "binary.toml").write_bytes(b"\x89PNG\r\n\x1a\n\x00\xff\xfe")
    row("a binary pipeline file", ["build-gt", c, "-o", "w4", "--pipeline", "binary.toml"])

    def variant(name: str, edit) -> str:
        d = base / "variants" / name
        shutil.copytree(cap, d)
        m = json.loads((d / "capture.json").read_text())
        edit(d, m)
        (d / "capture.json").write_text(json.dumps(m))
        return short(d, base)

    import numpy as np

    from rigdata.io.images import read_png, write_png

    def black(d, m):
        write_png(d / "images/p4_tele.png", np.zeros_like(read_png(d / "images/p4_tele.png")))

    b = variant("black", black)
    row("an all-black view: validate", ["validate", b])
    row(
        "an all-black view: build-gt (it is left out, recorded in mvs/stage.json)",
        ["build-gt", b, "-o", "wb", "--pipeline", P],
    )
    row(
        "intrinsics with the wrong parameter count",
        [
            "validate",
            variant(
                "params",
                lambda d, m: m["views"][0]["prior_intrinsics"].update(
                    params=m["views"][0]["prior_intrinsics"]["params"][:3]
                ),
            ),
        ],
    )
    row(
        "one image file for two views",
        [
            "validate",
            variant("same", lambda d, m: m["views"][1].update(image=m["views"][0]["image"])),
        ],
    )

    def dp_same(d, m):
        v = next(v for v in m["views"] if "dual_pixel" in v)
        v["dual_pixel"]["b"] = v["dual_pixel"]["a"]

    row("DP half a = b", ["validate", variant("dpsame", dp_same)])

    def two_wide(d, m):
        next(v for v in m["views"] if v["camera"] == "tele")["camera"] = "wide"

    tw = variant("twowide", two_wide)
    row("two wide views on one phone: validate", ["validate", tw])
    row("two wide views on one phone: sfm", ["sfm", tw, "-o", "wtw"])

    def link_out(d, m):
        shutil.copy(d / "images/p0_wide.png", base / "outside.png")
        (d / "images/p0_wide.png").unlink()
        os.symlink(base / "outside.png", d / "images/p0_wide.png")

    row("a symlink out of the capture", ["validate", variant("link", link_out)])
    row(
        "a capture id ending in a newline",
        ["validate", variant("newline", lambda d, m: m.update(capture_id=m["capture_id"] + "\n"))],
    )

    # ---- stale caches and packs
    from rigdata.io.jsonio import read_json, write_json

    rec = read_json(base / "w/mvs/stage.json")
    rec["algorithm"] = "0"
    write_json(base / "w/mvs/stage.json", rec)
    rc, first = rigdata("build-gt", c, "-o", "w", "--pipeline", P)
    p = subprocess.run(
        [sys.executable, "-m", "rigdata.cli", "build-gt", c, "-o", "w", "--pipeline", P],
        capture_output=True,
        text=True,
    )
    ROWS.append(
        (
            "a stage record from other code (algorithm version 0)",
            f"rigdata build-gt {c} -o w --pipeline {P}",
            str(rc),
            next((ln for ln in p.stderr.splitlines() if "redoing" in ln), "(nothing redone)"),
            "n/a",
        )
    )
    rec = read_json(base / "w/mvs/stage.json")
    rec["algorithm"] = "0"
    write_json(base / "w/mvs/stage.json", rec)
    p = subprocess.run(
        [sys.executable, "-m", "rigdata.cli", "build-gt", c, "-o", "w", "--pipeline", P],
        capture_output=True,
        text=True,
    )
    ROWS[-1] = (
        ROWS[-1][0],
        ROWS[-1][1],
        str(p.returncode),
        next((ln for ln in p.stderr.splitlines() if "redoing" in ln), "(nothing redone)"),
        "n/a",
    )
    assert rigdata("build-gt", c, "-o", "w", "--pipeline", P, "--set", "mvs.num_planes=24")[0] == 0
    row(
        "pack after mvs was rebuilt with other settings (rectified/ stale)",
        ["pack", "w", "-o", "s-stale"],
    )
    assert (
        rigdata("rectify", "w", "--pipeline", P)[0] == 0
        and rigdata("occlusion-mask", "w", "--pipeline", P)[0] == 0
    )
    shutil.copytree(base / "w", base / "w-copy")
    row("two work folders with one capture id", ["pack", "w", "w-copy", "-o", "s-dup"])

    # ---- shards
    assert rigdata("pack", "w", "-o", "s", "--test-fraction", "0")[0] == 0  # the sample in train
    idx = read_json(base / "s/index.json")
    shard = base / "s" / idx["shards"][0]["name"]
    shutil.copytree(base / "s", base / "s-both")
    i2 = read_json(base / "s-both/index.json")
    cid = (i2["split"]["train"] + i2["split"]["test"])[0]
    i2["split"]["train"] = sorted(set(i2["split"]["train"]) | {cid})
    i2["split"]["test"] = sorted(set(i2["split"]["test"]) | {cid})
    write_json(base / "s-both/index.json", i2)
    row("verify: a sample in both splits", ["verify", "s-both"])
    shutil.copytree(base / "s", base / "s-stray")
    shutil.copy(shard, base / "s-stray/train-000099.tar")
    row("verify: a stray unindexed shard", ["verify", "s-stray"])

    def reseal(dst: str, extra: tarfile.TarInfo, data: bytes | None) -> None:
        shutil.copytree(base / "s", base / dst)
        idx = read_json(base / dst / "index.json")
        p = base / dst / idx["shards"][0]["name"]
        with tarfile.open(p) as t:
            members = [(m, t.extractfile(m).read()) for m in t]
        with tarfile.open(p, "w") as t:
            for m, d in members:
                t.addfile(m, __import__("io").BytesIO(d))
            t.addfile(extra, __import__("io").BytesIO(data) if data is not None else None)
        from rigdata.io.files import sha256_file

        idx["shards"][0]["sha256"], idx["shards"][0]["bytes"] = sha256_file(p), p.stat().st_size
        write_json(base / dst / "index.json", idx)

    key = idx["shards"][0]["keys"][0]
    link = tarfile.TarInfo(f"{key}.evil.png")
    link.type, link.linkname = tarfile.SYMTYPE, "/etc/passwd"
    reseal("s-link", link, None)
    row("verify: a symlink member", ["verify", "s-link"])
    extra = tarfile.TarInfo(f"{key}.extra.bin")
    extra.size = 3
    reseal("s-extra", extra, b"abc")
    row(
        "train-reference on a resealed shard with unexpected members",
        ["train-reference", "s-extra", "--out", "run2", "--steps", "2"],
    )

    # ---- killed commands' temporaries
    dead = 2**22 + 777
    (base / f".rigdata-tmp-s-{dead}").mkdir()
    (base / "w" / f".rigdata-tmp-mvs-{dead}").mkdir()
    rigdata("pack", "w", "-o", "s", "--force", "--test-fraction", "0")
    rc = row(
        "rerun after killed pack and build-gt (their temporaries)",
        ["build-gt", c, "-o", "w", "--pipeline", P, "--force"],
    )
    gone = (
        not (base / f".rigdata-tmp-s-{dead}").exists()
        and not (base / "w" / f".rigdata-tmp-mvs-{dead}").exists()
    )
    ROWS[-1] = ROWS[-1][:3] + (
        ROWS[-1][3] + (" (temporaries removed)" if gone else " (temporaries LEFT)"),
        ROWS[-1][4],
    )

    # ---- the environment: read-only and full disks (tmpfs, needs root)
    if os.geteuid() == 0 and shutil.which("mount"):
        ro, full = base / "ro", base / "full"
        ro.mkdir()
        full.mkdir()
        ok_ro = (
            subprocess.run(
                ["mount", "-t", "tmpfs", "-o", "ro,size=1m", "tmpfs", str(ro)]
            ).returncode
            == 0
        )
        ok_full = (
            subprocess.run(
                ["mount", "-t", "tmpfs", "-o", "size=96k", "tmpfs", str(full)]
            ).returncode
            == 0
        )
        try:
            if ok_ro:
                row("a read-only disk", ["build-gt", c, "-o", "ro/w", "--pipeline", P])
            if ok_full:
                row("a full disk", ["build-gt", c, "-o", "full/w", "--pipeline", P])
        finally:
            for m in (ro, full):
                subprocess.run(["umount", str(m)], capture_output=True)
        if not (ok_ro and ok_full):
            ROWS.append(("read-only / full disk", "(tmpfs mount refused here)", "skipped", "", ""))
    else:
        ROWS.append(("read-only / full disk", "(needs root for tmpfs mounts)", "skipped", "", ""))

    issue23_cases(base)
    return report(base)


def report(base: Path) -> int:
    print("| case | command | exit | first message line | others' files untouched |")
    print("| --- | --- | --- | --- | --- |")
    for r in ROWS:
        print("| " + " | ".join(x if i != 1 else f"`{x}`" for i, x in enumerate(r)) + " |")
    bad = [r for r in ROWS if r[2] == "1" or "Traceback" in r[3] or r[4].startswith("NO")]
    print(
        f"\n{len(ROWS)} cases; {len(bad)} with an internal error, a traceback or touched files (in {base})"
    )
    return 1 if bad else 0


def issue23_cases(base: Path) -> None:
    """The second fault campaign (issue 23): writes outside rigdata's outputs, mixed captures and
    stale inputs, inputs and settings that exhaust the machine, internal errors. On a fresh
    tiny capture (seed 77), the truth calibration and ``pipelines/fast.toml``."""
    import struct
    import zlib

    from rigdata.io.files import sha256_file
    from rigdata.io.images import read_png, write_png
    from rigdata.io.jsonio import read_json, write_json
    from rigdata.sim import simulate as sim

    b = base / "i23"
    b.mkdir(exist_ok=True)
    os.chdir(b)
    fast = str(ROOT / "pipelines/fast.toml")
    cap = sim.run(b / "caps", count=1, seed=77, preset="tiny", progress=False)[0]
    other = sim.run(b / "caps", count=1, seed=78, preset="tiny", progress=False)[0]
    shutil.copy(cap / "truth/calibration.json", b / "calib.json")
    c = short(cap, b)
    base_args = ["--pipeline", fast]
    assert rigdata("build-gt", c, "-o", "w", "--calibration", "calib.json", *base_args)[0] == 0
    assert rigdata("rectify", "w", *base_args)[0] == 0
    assert rigdata("occlusion", "w", *base_args)[0] == 0
    assert rigdata("pack", "w", "-o", "s", "--test-fraction", "0")[0] == 0

    def mark(ok: bool) -> None:
        ROWS[-1] = ROWS[-1][:4] + ("yes" if ok else "NO",)

    def png_header(w: int, h: int) -> bytes:
        def chunk(k: bytes, d: bytes) -> bytes:
            return struct.pack(">I", len(d)) + k + d + struct.pack(">I", zlib.crc32(k + d))

        return (
            b"\x89PNG\r\n\x1a\n"
            + chunk(b"IHDR", struct.pack(">IIBBBBB", w, h, 8, 2, 0, 0, 0))
            + chunk(b"IDAT", zlib.compress(b"\0" * 64))
            + chunk(b"IEND", b"")
        )

    def reseal(src: str, dst: str, rename=None, replace=None, keys=None) -> None:
        shutil.copytree(b / src, b / dst)
        idx = read_json(b / dst / "index.json")
        sh = b / dst / idx["shards"][0]["name"]
        with tarfile.open(sh) as t:
            members = [(m, t.extractfile(m).read()) for m in t]
        with tarfile.open(sh, "w") as t:
            for m, d in members:
                if rename:
                    m.name = rename(m.name)
                if replace and m.name.endswith(replace[0]):
                    d = replace[1]
                    m.size = len(d)
                t.addfile(m, __import__("io").BytesIO(d))
        idx["shards"][0]["sha256"], idx["shards"][0]["bytes"] = sha256_file(sh), sh.stat().st_size
        if keys is not None:
            idx["shards"][0]["keys"] = keys
        write_json(b / dst / "index.json", idx)

    key = read_json(b / "s/index.json")["shards"][0]["keys"][0]
    ck_dir = b / "ckrun"
    assert (
        rigdata("train-reference", "s", "--out", "ckrun", "--steps", "1", "--variant", "dc-only")[0]
        == 0
    )
    ck = "ckrun/checkpoint.pt"

    # ---- 1. writes and deletions outside rigdata's outputs
    target = b / "outside"
    reseal(
        "s", "s-abs", rename=lambda n: n.replace(key, f"{target}/evil", 1), keys=[f"{target}/evil"]
    )
    row("shard with absolute member keys: verify", ["verify", "s-abs"])
    row(
        "shard with absolute member keys: evaluate --prediction-dir",
        ["evaluate", "--checkpoint", ck, "s-abs", "--split", "train", "--prediction-dir", "pred"],
    )
    mark(not target.exists())
    (b / "dataset").mkdir()
    (b / "dataset/mine.txt").write_text("mine")
    row(
        "bench gt --label ../dataset",
        ["bench", "gt", "--out", "B", "--seeds", "1", "--preset", "tiny", "--label", "../dataset"],
    )
    mark((b / "dataset/mine.txt").read_text() == "mine")
    row(
        "bench gt --label an absolute path",
        [
            "bench",
            "gt",
            "--out",
            "B",
            "--seeds",
            "1",
            "--preset",
            "tiny",
            "--label",
            str(b / "dataset"),
        ],
    )
    mark((b / "dataset/mine.txt").read_text() == "mine")
    (b / "u").mkdir()
    (b / "u/config.json").write_text("my config")
    (b / "u/log.jsonl").write_text("my log\n")
    before = snapshot(b / "u")
    row(
        "train-reference --out a folder with a user's config.json",
        ["train-reference", "s", "--out", "u", "--steps", "1"],
    )
    mark(snapshot(b / "u") == before)
    (b / "d/logs").mkdir(parents=True)
    (b / "d/logs/sfm-colmap.log").write_text("my notes")
    row(
        "build-gt -o d with d/logs/sfm-colmap.log a user's file",
        ["build-gt", c, "-o", "d", *base_args],
    )
    mark((b / "d/logs/sfm-colmap.log").read_text() == "my notes")
    shutil.copytree(b / "s", b / "s-card")
    (b / "s-card/README.md").write_text("dataset card")
    row(
        "pack --force with a user's README.md in the shard folder",
        ["pack", "w", "-o", "s-card", "--force"],
    )
    mark((b / "s-card/README.md").read_text() == "dataset card")
    shutil.copytree(b / "w", b / "w-note")
    (b / "w-note/occlusion/notes.txt").write_text("mine")
    row(
        "occlusion --force with a user's file in WORK/occlusion/",
        ["occlusion", "w-note", "--force", *base_args],
    )
    mark((b / "w-note/occlusion/notes.txt").read_text() == "mine")
    (cap / "my-calibration.json").write_text("{}")
    row(
        "simulate again over a capture holding a user's file",
        ["simulate", "caps", "-n", "1", "-s", "77", "-p", "tiny"],
    )
    mark((cap / "my-calibration.json").read_text() == "{}")
    (cap / "my-calibration.json").unlink()
    before = (b / ck).read_bytes()
    row(
        "evaluate --out the checkpoint",
        ["evaluate", "--checkpoint", ck, "s", "--split", "train", "--out", ck],
    )
    mark((b / ck).read_bytes() == before)

    # ---- 2. silently wrong results with exit 0
    shutil.copytree(b / "w", b / "w-other")
    row(
        "rectify W --capture OTHER --force",
        ["rectify", "w-other", "--capture", short(other, b), "--force", *base_args],
    )
    row("... then pack", ["pack", "w-other", "-o", "s-other"])
    cap_e = b / "cap-edited"
    shutil.copytree(cap, cap_e)
    img = read_png(cap_e / "images/p2_wide.png")
    img[:8, :8] = 255 - img[:8, :8]
    write_png(cap_e / "images/p2_wide.png", img)
    shutil.copytree(b / "w", b / "w-edit")
    row(
        "an image edited after the build, then rectify",
        ["rectify", "w-edit", "--capture", "cap-edited", *base_args],
    )
    shutil.copytree(b / "w", b / "w1")
    rec = read_json(b / "w1/rectify/stage.json")
    rec["capture_id"] = "sim-tiny-s77-0001"
    write_json(b / "w1/rectify/stage.json", rec)
    row("pack w0 w0 w1", ["pack", "w", "w", "w1", "-o", "s-dup2"])
    row("audit W --truth OTHER/truth", ["audit", "w", "--truth", short(other / "truth", b)])
    cap_dp = b / "cap-dp"
    shutil.copytree(cap, cap_dp)
    m = read_json(cap_dp / "capture.json")
    next(v for v in m["views"] if "dual_pixel" in v)["dual_pixel"]["to_image"]["scale"] = [
        1e-308,
        1e-308,
    ]
    write_json(cap_dp / "capture.json", m)
    row(
        "a dual-pixel to_image.scale of 1e-308",
        ["build-gt", "cap-dp", "-o", "w-dp", "--calibration", "calib.json", *base_args],
    )
    import torch

    ckd = torch.load(b / ck, weights_only=True)
    for t in ckd["model"].values():
        if t.is_floating_point():
            t.fill_(float("nan"))
    (b / "nanrun").mkdir()
    torch.save(ckd, b / "nanrun/checkpoint.pt")
    row(
        "a checkpoint whose weights are all NaN: evaluate",
        ["evaluate", "--checkpoint", "nanrun/checkpoint.pt", "s", "--split", "train"],
    )
    reseal("s", "s-big", replace=(".left.png", png_header(30000, 30000)))
    row("a shard with a 30000x30000 left.png (checksum fixed): verify", ["verify", "s-big"])
    row("... evaluate", ["evaluate", "--checkpoint", ck, "s-big", "--split", "train"])

    # ---- 3. input that exhausts memory or time, or crashes
    for side in (30000, 100000):
        cb = b / f"cap-bomb{side}"
        shutil.copytree(cap, cb)
        (cb / "images/p0_wide.png").write_bytes(png_header(side, side))
        row(
            f"a {side}x{side} decompression-bomb PNG as a view: validate",
            ["validate", short(cb, b)],
        )
    row(
        "--calibration /dev/zero",
        ["build-gt", c, "-o", "w-zero", "--calibration", "/dev/zero", *base_args],
    )
    cz = b / "cap-zero"
    shutil.copytree(cap, cz)
    (cz / "capture.json").unlink()
    (cz / "capture.json").symlink_to("/dev/zero")
    row("capture.json a link to /dev/zero", ["validate", "cap-zero"])
    cf = b / "cap-fifo"
    shutil.copytree(cap, cf)
    (cf / "capture.json").unlink()
    os.mkfifo(cf / "capture.json")
    row("capture.json a FIFO", ["validate", "cap-fifo"], timeout=60)
    shutil.copytree(b / "w", b / "w-zrec")
    (b / "w-zrec/occlusion/stage.json").unlink()
    (b / "w-zrec/occlusion/stage.json").symlink_to("/dev/zero")
    row("a stage.json that is a link to /dev/zero: pack", ["pack", "w-zrec", "-o", "s-zrec"])
    for sets in (
        ["mvs.width=16384", "mvs.height=16384"],
        ["mvs.sigma_spatial=0.0001"],
        ["mvs.grid_oversample=100000"],
        ["mvs.zncc_window=100001"],
        ["mvs.sigma_range=1e-9"],
        ["confidence.edge_band_px=1000000000"],
        ["rectify.width=16384", "rectify.height=16384", "rectify.focal_scale=200"],
        ["mvs.width=4000", "mvs.height=3000"],
    ):
        args = ["build-gt", c, "-o", "w-set", "--calibration", "calib.json", *base_args]
        for st in sets:
            args += ["--set", st]
        row(" ".join(f"--set {st}" for st in sets), args)
    c60 = b / "cap-60k"
    shutil.copytree(cap, c60)
    m = read_json(c60 / "capture.json")
    m["views"] = m["views"] * 6000
    write_json(c60 / "capture.json", m)
    row("a manifest with 60,000 views", ["validate", "cap-60k"])
    import asyncio

    from distributed import Scheduler

    box: dict = {}
    stop = threading.Event()

    def serve():
        async def go():
            s = await Scheduler(host="127.0.0.1", port=0, dashboard_address=None)
            box["addr"] = s.address
            while not stop.is_set():
                await asyncio.sleep(0.1)
            await s.close()

        asyncio.run(go())

    th = threading.Thread(target=serve, daemon=True)
    th.start()
    while "addr" not in box:
        __import__("time").sleep(0.1)
    row(
        "run --scheduler to a Dask scheduler with no workers",
        [
            "run",
            c,
            "-o",
            "r-noworkers",
            *base_args,
            "--scheduler",
            box["addr"],
            "--worker-timeout",
            "10",
        ],
    )
    stop.set()
    row(
        "run --native-threads 100000",
        ["run", c, "-o", "r-threads", *base_args, "--native-threads", "100000"],
    )
    row("run --workers 1000", ["run", c, "-o", "r-workers", *base_args, "--workers", "1000"])

    # ---- internal errors instead of a clear message
    if os.geteuid() == 0 and shutil.which("mount"):
        full = b / "full"
        full.mkdir()
        if (
            subprocess.run(
                ["mount", "-t", "tmpfs", "-o", "size=400k", "tmpfs", str(full)]
            ).returncode
            == 0
        ):
            try:
                row("a full disk during pack", ["pack", "w", "-o", "full/s"])
                row("a full disk during pack --force", ["pack", "w", "-o", "full/s", "--force"])
                row(
                    "a full disk during a checkpoint",
                    [
                        "train-reference",
                        "s",
                        "--out",
                        "full/run",
                        "--steps",
                        "1",
                        "--variant",
                        "dc-only",
                    ],
                )
            finally:
                subprocess.run(["umount", str(full)], capture_output=True)
    ckv = torch.load(b / ck, weights_only=True)
    ckv["variant"] = "du2net"
    (b / "varrun").mkdir()
    torch.save(ckv, b / "varrun/checkpoint.pt")
    row(
        "a checkpoint whose variant was edited",
        ["evaluate", "--checkpoint", "varrun/checkpoint.pt", "s", "--split", "train"],
    )
    cks = torch.load(b / ck, weights_only=True)
    name = next(k for k, t in cks["model"].items() if t.ndim == 4)
    cks["model"][name] = torch.zeros(1, 1, 1, 1)
    (b / "shaperun").mkdir()
    torch.save(cks, b / "shaperun/checkpoint.pt")
    row(
        "a checkpoint with a tensor shape edited",
        ["evaluate", "--checkpoint", "shaperun/checkpoint.pt", "s", "--split", "train"],
    )
    row(
        "evaluate --device tpu",
        ["evaluate", "--checkpoint", ck, "s", "--split", "train", "--device", "tpu"],
    )
    with open(ck_dir / "log.jsonl", "a") as f:
        f.write('{"step": 3, "total": "x"\n\x00garbage\n')
    row(
        "a corrupt log.jsonl on --resume",
        [
            "train-reference",
            "s",
            "--out",
            "ckrun",
            "--steps",
            "2",
            "--variant",
            "dc-only",
            "--resume",
        ],
    )
    (b / "Breal").mkdir()
    (b / "Breal/.rigdata-output").write_text('{"kind": "bench-real"}')
    (b / "elsewhere").mkdir()
    (b / "elsewhere/precious").write_text("mine")
    (b / "Breal/work").symlink_to(b / "elsewhere")
    row("bench real with its work folder a symlink", ["bench", "real", "--out", "Breal"])
    mark((b / "elsewhere/precious").read_text() == "mine")
    row(
        "--eval-every with no test split",
        [
            "train-reference",
            "s",
            "--out",
            "evrun",
            "--steps",
            "100",
            "--eval-every",
            "10",
            "--variant",
            "dc-only",
        ],
    )
    os.chdir(base)


if __name__ == "__main__":
    sys.exit(main())
