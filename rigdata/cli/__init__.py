"""The ``rigdata`` command line. Thin wrappers: every command calls a stage's ``run`` (or a
benchmark's), and :class:`_Group` turns every error into a clear message and an exit code.

One module per command family: :mod:`~rigdata.cli.capture` (``simulate``, ``validate``),
:mod:`~rigdata.cli.stages` (``sfm``, ``build-gt``, ``rectify``, ``occlusion``, ``audit``),
:mod:`~rigdata.cli.dataset` (``run``, ``pack``, ``verify``), :mod:`~rigdata.cli.train`
(``train-reference``, ``evaluate``); ``bench`` is :mod:`rigdata.bench`'s click group. The
options they share are :mod:`rigdata.options`.

Layer: the top; it may import everything, nothing imports it.
"""

from __future__ import annotations

import logging
import os
import sys

import click

from rigdata import __version__
from rigdata.errors import RigdataError

log = logging.getLogger("rigdata")


class _Group(click.Group):
    """Turns rigdata errors into a clear message and exit code, never a traceback."""

    def invoke(self, ctx):
        try:
            return super().invoke(ctx)
        except RigdataError as e:
            click.echo(f"error: {e}", err=True)
            sys.exit(e.exit_code)
        except OSError as e:  # the environment (disk full, read-only, permissions): not a bug
            from rigdata.io.atomic import describe_os_error

            why = describe_os_error(e)
            if why is None:
                if ctx.obj and ctx.obj.get("debug"):
                    raise
                click.echo(
                    f"internal error: {type(e).__name__}: {e} (rerun with --debug for a traceback)",
                    err=True,
                )
                sys.exit(1)
            click.echo(f"error: {why}", err=True)
            sys.exit(2)
        except (click.exceptions.Exit, click.exceptions.Abort, click.ClickException, SystemExit):
            raise
        except KeyboardInterrupt:
            click.echo("interrupted", err=True)
            sys.exit(130)
        except Exception as e:  # a bug, not bad input: still no traceback unless asked
            if ctx.obj and ctx.obj.get("debug"):
                raise
            click.echo(
                f"internal error: {type(e).__name__}: {e} (rerun with --debug for a traceback)",
                err=True,
            )
            sys.exit(1)


@click.group(
    cls=_Group, context_settings={"help_option_names": ["-h", "--help"], "max_content_width": 100}
)
@click.version_option(__version__, prog_name="rigdata")
@click.option("-v", "--verbose", count=True, help="Debug logging (-vv: Dask's own messages too).")
@click.option("-q", "--quiet", is_flag=True, help="Only warnings and errors; no progress bars.")
@click.option("--debug", is_flag=True, help="Show tracebacks of internal errors.")
@click.pass_context
def main(ctx: click.Context, verbose: int, quiet: bool, debug: bool) -> None:
    """rigdata: ground-truth depth datasets from five-phone rig captures (the Du²Net pipeline).

    \b
    Stages:  simulate -> validate -> sfm -> build-gt -> rectify -> occlusion -> pack -> verify
             -> train-reference -> evaluate;  `run` does validate..pack for many captures on Dask
    Conventions: OpenCV camera frame (x right, y down, z forward), poses cam_from_world,
    metres, quaternions (w, x, y, z), pixel centres at integer coordinates, z-depth.
    """
    level = logging.WARNING if quiet else (logging.DEBUG if verbose else logging.INFO)
    logging.basicConfig(
        level=level, format="%(levelname)s %(name)s: %(message)s", stream=sys.stderr
    )
    # also when a handler was installed before (an embedding program)
    logging.getLogger().setLevel(level)
    for noisy in ("distributed", "dask", "tornado", "bokeh"):  # Dask's chatter only with -vv
        logging.getLogger(noisy).setLevel(logging.DEBUG if verbose >= 2 else logging.ERROR)
    if verbose < 2:
        # distributed sets its loggers from dask's config ("logging") when it is first imported,
        # after this (a run's every connection at INFO, and at a cluster's close a traceback
        # logged at INFO): the config says the same as above
        os.environ.setdefault("DASK_LOGGING__DISTRIBUTED", "error")
    ctx.obj = {"debug": debug, "progress": not quiet and sys.stderr.isatty()}


def _register() -> None:
    from rigdata.bench import group as bench_group
    from rigdata.cli import capture, dataset, stages, train

    for mod in (capture, stages, dataset, train):
        for cmd in vars(mod).values():
            if isinstance(cmd, click.Command) and cmd.name not in main.commands:
                main.add_command(cmd)
    main.add_command(bench_group, "bench")
    main.add_command(stages.occlusion_mask, "occlusion-mask")  # the paper's name for it


_register()
