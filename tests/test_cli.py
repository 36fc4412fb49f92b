"""The command line's conventions: log levels, per-benchmark help, one name per stage."""

from __future__ import annotations

import logging

import pytest
from click.testing import CliRunner

from rigdata.cli import main


@pytest.fixture
def root_level():
    root = logging.getLogger()
    before = root.level
    yield root
    root.setLevel(before)


@pytest.mark.parametrize(
    ("flags", "level"), [([], logging.INFO), (["-v"], logging.DEBUG), (["-q"], logging.WARNING)]
)
def test_verbosity_flags_set_the_log_level(flags, level, tiny_capture, root_level):
    r = CliRunner().invoke(main, [*flags, "validate", str(tiny_capture)])
    assert r.exit_code == 0, r.output
    assert root_level.level == level


@pytest.mark.parametrize(
    ("sub", "option"),
    [
        ("mvs", "--planes"),
        ("sfm", "--pipeline"),
        ("pack", "--copies"),
        ("train", "--steps"),
        ("run", "--workers"),
        ("gt", "--distortion"),
        ("gt", "--time"),
        ("gt", "--realism"),
        ("sfm", "--plot"),
        ("real", "--scale"),
    ],
)
def test_each_benchmark_lists_its_own_options(sub, option):
    r = CliRunner().invoke(main, ["bench", sub, "--help"])
    assert r.exit_code == 0, r.output
    assert option in r.output and f"bench {sub}" in r.output


def test_the_occlusion_stage_answers_to_its_name_and_to_its_alias(tmp_path):
    helps = CliRunner().invoke(main, ["--help"]).output
    assert "occlusion " in helps and "occlusion-mask" in helps
    outs = [
        CliRunner().invoke(main, [name, str(tmp_path)]) for name in ("occlusion", "occlusion-mask")
    ]
    assert all(o.exit_code == 2 for o in outs)
    assert outs[0].output == outs[1].output and "rigdata rectify" in outs[0].output


def test_run_takes_the_pipeline_as_an_option(tiny_capture, tmp_path):
    r = CliRunner().invoke(main, ["run", "--help"])
    assert "--pipeline" in r.output
    # a missing pipeline file is named, as with every other command
    r = CliRunner().invoke(
        main,
        [
            "run",
            "--pipeline",
            str(tmp_path / "nope.toml"),
            str(tiny_capture),
            "-o",
            str(tmp_path / "o"),
        ],
    )
    assert r.exit_code == 2 and "nope.toml" in r.output


@pytest.mark.parametrize("sub", ["gt", "real"])
def test_benchmarks_never_fill_a_users_folder(sub, tmp_path):
    user = tmp_path / "mine"
    user.mkdir()
    (user / "thesis.txt").write_text("keep")
    args = ["-q", "bench", sub, "--out", str(user)] + (
        ["--preset", "tiny", "--seeds", "1"] if sub == "gt" else []
    )
    r = CliRunner().invoke(main, args)
    assert r.exit_code == 2 and "never overwrites" in r.output, r.output
    assert [p.name for p in user.iterdir()] == ["thesis.txt"] and (
        user / "thesis.txt"
    ).read_text() == "keep"


def test_simulate_and_sfm_take_lenses_and_colmap_models(tmp_path):
    """`simulate --distortion phone` writes a capture behind lenses; `--calibration` takes a
    COLMAP model folder as well as a calibration.json, and names what is wrong with one."""
    r = CliRunner().invoke(
        main, ["-q", "simulate", str(tmp_path), "--preset", "tiny", "--distortion", "phone"]
    )
    assert r.exit_code == 0, r.output
    cap = tmp_path / "sim-tiny-phone-s0-0000"
    assert (cap / "capture.json").is_file()
    assert "COLMAP sparse model" in CliRunner().invoke(main, ["sfm", "--help"]).output
    empty = tmp_path / "empty"
    empty.mkdir()
    r = CliRunner().invoke(
        main, ["sfm", str(cap), "-o", str(tmp_path / "w"), "--calibration", str(empty)]
    )
    assert r.exit_code == 2 and "not a COLMAP sparse model" in r.output and "empty" in r.output


def test_dasks_chatter_stays_quiet_after_distributed_is_imported(tiny_capture):
    """distributed sets its loggers from dask's config when it is first imported, after the
    CLI set them: without -vv the config says ERROR too (a `run` logged every connection at
    INFO, and a traceback at its cluster's close). In a fresh process, as a user's command."""
    import os
    import subprocess
    import sys

    code = (
        "import logging, sys\n"
        "from rigdata.cli import main\n"
        "try:\n"
        "    main(['-q', 'validate', sys.argv[1]], standalone_mode=False)\n"
        "except SystemExit:\n"
        "    pass\n"
        "import distributed\n"
        "print(logging.getLogger('distributed').getEffectiveLevel())\n"
    )
    env = {k: v for k, v in os.environ.items() if not k.startswith("DASK_")}
    r = subprocess.run(
        [sys.executable, "-c", code, str(tiny_capture)],
        capture_output=True,
        text=True,
        env=env,
        timeout=120,
    )
    assert r.returncode == 0, r.stderr
    assert int(r.stdout.split()[-1]) == logging.ERROR, r.stdout
