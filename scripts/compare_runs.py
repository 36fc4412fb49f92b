"""Byte-identity check of two rigdata run folders (the same captures and settings, one built
before a change and one after).

Usage: ``python3 scripts/compare_runs.py OLD NEW``. Every file of either run must have its
counterpart in the other; binary files must be byte-identical; JSON files are compared value
by value without the keys that differ between any two runs (timings, versions, absolute paths,
``created_by``); a shard is compared member by member (its ``meta.json`` as JSON) and as a
whole. Prints the differences and a summary line; exits 1 when anything differs.
"""

from __future__ import annotations

import json
import sys
import tarfile
from pathlib import Path

VOLATILE = {
    "seconds",
    "timings",
    "started",
    "versions",
    "ba_seconds",
    "capture_dir",
    "features_s",
    "matching_s",
    "steps_per_s",
    "work",
    "created_by",
}
SKIP = {".lock", "report.html"}


def norm(x, path: str = ""):
    """``x`` without its volatile keys (also every ``*_s`` and ``attempt_*`` timing); the hash of
    ``sfm/calibration.json`` is volatile too (the file holds SfM's timings; its content is
    compared on its own)."""
    if isinstance(x, dict):
        out = {}
        for k, v in x.items():
            if k == "sfm/calibration.json" and path.endswith(("inputs", "outputs")):
                continue
            if k in VOLATILE or (
                isinstance(k, str) and (k.endswith("_s") or k.startswith("attempt_"))
            ):
                continue
            out[k] = norm(v, f"{path}/{k}")
        return out
    if isinstance(x, list):
        return [norm(v, path) for v in x]
    return x


def diff(a, b, path: str = "") -> list[str]:
    if type(a) is not type(b):
        return [f"{path}: {type(a).__name__} vs {type(b).__name__}"]
    if isinstance(a, dict):
        out = []
        for k in sorted(set(a) | set(b), key=str):
            if k not in a or k not in b:
                out.append(f"{path}/{k}: only in {'new' if k in b else 'old'}")
            else:
                out += diff(a[k], b[k], f"{path}/{k}")
        return out
    if isinstance(a, list):
        if len(a) != len(b):
            return [f"{path}: length {len(a)} vs {len(b)}"]
        return sum((diff(x, y, f"{path}[{i}]") for i, (x, y) in enumerate(zip(a, b))), [])
    return [] if a == b else [f"{path}: {str(a)[:80]} vs {str(b)[:80]}"]


def compare_json(p: Path, q: Path, rel: str) -> list[str]:
    a, b = json.loads(p.read_text()), json.loads(q.read_text())
    if rel.endswith("index.json"):  # shard hashes: the tars are compared member by member
        for sh in a.get("shards", []) + b.get("shards", []):
            sh.pop("sha256", None), sh.pop("bytes", None)
        a.pop("source_digest", None), b.pop("source_digest", None)
    return [f"{rel}: {x}" for x in diff(norm(a), norm(b))]


def compare_tar(p: Path, q: Path, rel: str) -> list[str]:
    with tarfile.open(p) as ta, tarfile.open(q) as tb:
        ma = {m.name: ta.extractfile(m).read() for m in ta if m.isfile()}
        mb = {m.name: tb.extractfile(m).read() for m in tb if m.isfile()}
    if list(ma) != list(mb):
        return [f"{rel}: members differ"]
    bad = []
    for k in ma:
        if k.endswith("meta.json"):
            d = diff(norm(json.loads(ma[k])), norm(json.loads(mb[k])))
            bad += [f"{rel}:{k}: {x}" for x in d]
        elif ma[k] != mb[k]:
            bad.append(f"{rel}:{k}: bytes differ")
    return bad


def main(old: Path, new: Path) -> int:
    bad: list[str] = []
    counts = {"binary": 0, "json": 0, "tar": 0}
    files = {
        p.relative_to(root).as_posix()
        for root in (old, new)
        for p in root.rglob("*")
        if p.is_file() and p.name not in SKIP
    }
    for rel in sorted(files):
        p, q = old / rel, new / rel
        if not p.is_file() or not q.is_file():
            bad.append(f"only in {'new' if q.is_file() else 'old'}: {rel}")
            continue
        if p.suffix == ".json":
            bad += compare_json(p, q, rel)
            counts["json"] += 1
        elif p.suffix == ".tar":
            bad += compare_tar(p, q, rel)
            counts["tar"] += 1
        elif p.read_bytes() != q.read_bytes():
            bad.append(f"{rel}: bytes differ")
        else:
            counts["binary"] += 1
    for b in bad:
        print(b)
    print(
        f"{len(files)} files: {counts['binary']} binary byte-identical, {counts['json']} JSON "
        f"compared, {counts['tar']} shards compared member by member; {len(bad)} differences"
    )
    return 1 if bad else 0


if __name__ == "__main__":
    sys.exit(main(Path(sys.argv[1]), Path(sys.argv[2])))
