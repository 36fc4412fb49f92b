"""Byte-identity check of two rigdata run folders (old layout vs new).

Usage: python3 scripts/compare_runs.py OLD NEW (two `rigdata run -o` folders of the same
captures and settings, one built before a change and one after). Every file of the old run
has its counterpart (rectified/ -> rectify/); binary files must be byte-identical; JSON files
are compared value by value with the volatile keys (timings, versions, absolute paths) and
the renames of issue 10 mapped (stage name, SfM config nesting, record keys)."""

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
    "report.html",
    "steps_per_s",
    "work",
    "source_digest",
    "created_by",
}


def norm_key(k):
    return k.replace("rectified/", "rectify/") if isinstance(k, str) else k


def norm(x, path=""):
    if isinstance(x, dict):
        out = {}
        for k, v in x.items():
            if k == "sfm/calibration.json" and path.endswith(("inputs", "outputs")):
                continue  # calibration.json holds SfM's timings: its hash is volatile; its content is compared
            if k in VOLATILE or (
                isinstance(k, str) and (k.endswith("_s") or k.startswith("attempt_"))
            ):
                continue
            out[norm_key(k)] = norm(v, path + "/" + str(k))
        return out
    if isinstance(x, list):
        return [norm(v, path) for v in x]
    if isinstance(x, str):
        return x.replace("rectified/", "rectify/")
    return x


def diff(a, b, path=""):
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


def load_json(p):
    return json.loads(p.read_text())


def same_sfm_config(old_repr, new_dict):
    """The old SfM record stored its config as the SfmConfig's repr (a string): rebuild the new
    dict into an SfmConfig and compare the reprs."""
    from rigdata.stages.sfm import FinalAdjustment, SfmConfig

    cfg = SfmConfig(
        **{k: (FinalAdjustment(v) if k == "final_adjustment" else v) for k, v in new_dict.items()}
    )
    return str(cfg) == old_repr


def fix_old_record(d, rel):
    # the old SfM record nested its config as {"sfm": cfg, "calibration": None|"given"}
    if (
        rel.endswith("sfm/stage.json")
        and "config" in d
        and set(d["config"]) == {"sfm", "calibration"}
    ):
        d["config"] = d["config"]["sfm"]  # a repr string; compared by same_sfm_config
        d.pop("config_sha256", None)
    if d.get("stage") == "rectified":
        d["stage"] = "rectify"
    return d


def fix_known_changes(a, b, rel, notes):
    """What a later change (issue 9's two-view rule) added to the confidence record: the
    algorithm version 2 and each view's partner count and rule (the maps are unchanged)."""
    if (
        rel.endswith("confidence/stage.json")
        and a.get("algorithm") == "1"
        and b.get("algorithm") == "2"
    ):
        a.pop("algorithm"), b.pop("algorithm")
        for v in b.get("stats", {}).get("per_view", {}).values():
            v.pop("partners", None), v.pop("rule", None)
        notes.append(
            "confidence/stage.json: algorithm 1 -> 2 and per-view partners/rule added (the two-view "
            "rule); every conf_<view>.exr byte-identical"
        )


old, new = Path(sys.argv[1]), Path(sys.argv[2])
bad, n_bin, n_json, notes = [], 0, 0, []
for p in sorted(old.rglob("*")):
    if not p.is_file() or p.name in (".lock", "report.html"):
        continue
    rel = p.relative_to(old).as_posix()
    q = new / rel.replace("rectified/", "rectify/")
    if not q.is_file():
        bad.append(f"missing in new: {rel}")
        continue
    if p.suffix == ".json":
        a, b = load_json(p), load_json(q)
        if rel.endswith("stage.json"):
            a = fix_old_record(a, rel)
            fix_known_changes(a, b, rel, notes)
            if rel.endswith("sfm/stage.json"):
                b.pop("config_sha256", None)
                if isinstance(a["config"], str):
                    if not same_sfm_config(a.pop("config"), b.pop("config")):
                        bad.append(f"{rel}: the SfM configuration differs")
                    notes.append(
                        "sfm/stage.json: the old record's config was the SfmConfig's repr string; "
                        "the new one's dict rebuilds the identical SfmConfig"
                    )
                notes.append(
                    "sfm/stage.json: config_sha256 differs by design (the config is no longer nested)"
                )
        if rel.endswith("index.json"):  # pipeline block: old = first work folder's records
            pa, pb = a.pop("pipeline"), b.pop("pipeline")
            if set(pa.get("sfm", {})) == {"sfm", "calibration"}:
                if not same_sfm_config(pa.pop("sfm")["sfm"], pb.pop("sfm")):
                    bad.append(f"{rel}: pipeline.sfm differs")
            pa["rectify"] = pa.pop("rectified", pa.get("rectify"))
            d = diff(norm(pa), norm(pb), "pipeline")
            bad += [f"{rel}: {x}" for x in d]
        if rel.endswith("index.json"):  # shard hashes: the tars are compared member by member below
            for sh in a["shards"] + b["shards"]:
                sh.pop("sha256"), sh.pop("bytes")
        if rel == "run.json":
            for c in a["captures"]:
                c["stages"]["rectify"] = c["stages"].pop("rectified")
        d = diff(norm(a), norm(b))
        bad += [f"{rel}: {x}" for x in d]
        n_json += 1
    elif p.suffix == ".tar":
        ta, tb = tarfile.open(p), tarfile.open(q)
        ma = {m.name: ta.extractfile(m).read() for m in ta if m.isfile()}
        mb = {m.name: tb.extractfile(m).read() for m in tb if m.isfile()}
        if list(ma) != list(mb):
            bad.append(f"{rel}: members differ")
        for k in ma:
            if k.endswith("meta.json"):
                d = diff(norm(json.loads(ma[k])), norm(json.loads(mb[k])))
                bad += [f"{rel}:{k}: {x}" for x in d]
            elif ma[k] != mb.get(k):
                bad.append(f"{rel}:{k}: bytes differ")
        n_bin += 1
        if p.read_bytes() != q.read_bytes():
            notes.append(
                f"{rel}: tar bytes differ (meta.json names rectify/ where it named rectified/); "
                "every other member byte-identical"
            )
    else:
        if p.read_bytes() != q.read_bytes():
            bad.append(f"bytes differ: {rel}")
        n_bin += 1
extra = sorted(
    q.relative_to(new).as_posix()
    for q in new.rglob("*")
    if q.is_file()
    and not (old / q.relative_to(new).as_posix().replace("rectify/", "rectified/")).is_file()
)
print(f"{old} vs {new}: {n_bin} binary files, {n_json} JSON files compared; {len(bad)} differences")
for b in bad:
    print("  DIFF", b)
for n in sorted(set(notes)):
    print("  note:", n)
print("  only in new:", ", ".join(extra) or "-")
