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
    a = ap.parse_args()
    base = a.keep or Path(tempfile.mkdtemp(prefix="rigdata-cases-"))
    base.mkdir(parents=True, exist_ok=True)
    os.chdir(base)
    sys.path.insert(0, str(ROOT))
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

    print("| case | command | exit | first message line | others' files untouched |")
    print("| --- | --- | --- | --- | --- |")
    for r in ROWS:
        print("| " + " | ".join(x if i != 1 else f"`{x}`" for i, x in enumerate(r)) + " |")
    bad = [r for r in ROWS if r[2] == "1" or "Traceback" in r[3] or r[4].startswith("NO")]
    print(
        f"\n{len(ROWS)} cases; {len(bad)} with an internal error, a traceback or touched files (in {base})"
    )
    return 1 if bad else 0


if __name__ == "__main__":
    sys.exit(main())
