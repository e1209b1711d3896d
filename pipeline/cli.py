"""The ``fes`` command (DESIGN.md section 6): parses arguments and calls the runner or a stage.

Logging is configured here and nowhere else: one stderr handler on the package logger
``pipeline`` that writes through tqdm, so log lines do not break the progress bar. Results go to
files (or, for ``fes design``, to stdout); progress, logs and the run summary go to stderr.

Exit status: 0 success, 1 when a session (or a cohort stage) failed, 2 for usage errors (argparse,
a nonexistent ROOT, a folder without sessions).
"""

from __future__ import annotations

import argparse
import json
import logging
import sys
from pathlib import Path

from pipeline.constants import COHORTS, SOUZA2019_COHORTS

EXIT_OK, EXIT_FAILED, EXIT_USAGE = 0, 1, 2

# The seed datasets/example was generated with (Makefile: make example).
_DEFAULT_SEED = 1


class _TqdmHandler(logging.Handler):
    def emit(self, record: logging.LogRecord) -> None:
        from tqdm import tqdm

        try:
            tqdm.write(self.format(record), file=sys.stderr)
        except Exception:
            self.handleError(record)


def _configure_logging(*, quiet: bool, verbose: int) -> None:
    level = logging.ERROR if quiet else logging.INFO if verbose else logging.WARNING
    logger = logging.getLogger("pipeline")
    for handler in list(logger.handlers):
        if isinstance(handler, _TqdmHandler):
            logger.removeHandler(handler)
    handler = _TqdmHandler()
    handler.setFormatter(logging.Formatter("%(levelname)s %(name)s: %(message)s"))
    logger.addHandler(handler)
    logger.setLevel(level)
    logger.propagate = False


def parse_range(text: str) -> list[float]:
    """``"45:90:5"`` -> 45, 50, ..., 90 (end included); ``"60"`` -> [60]; ``"45,60"`` -> both.

    Raises
    ------
    argparse.ArgumentTypeError
        Not a number, a ``start:stop:step`` with step <= 0 or stop < start, or too many values.
    """
    try:
        if ":" not in text:
            values = [float(v) for v in text.replace(",", " ").split()]
        else:
            parts = [float(v) for v in text.split(":")]
            if len(parts) != 3:
                raise ValueError
            start, stop, step = parts
            if step <= 0 or stop < start:
                raise argparse.ArgumentTypeError(
                    f"range {text!r}: need start <= stop and step > 0 (start:stop:step)")
            n = int(round((stop - start) / step))
            if n > 10_000:
                raise argparse.ArgumentTypeError(f"range {text!r} has more than 10000 values")
            # Rounding to 12 digits keeps 1.5:4:0.5 from producing 3.5000000000000004.
            values = [round(start + i * step, 12) for i in range(n + 1)
                      if start + i * step <= stop + 1e-9 * max(1.0, abs(stop))]
    except ValueError:
        raise argparse.ArgumentTypeError(
            f"expected a number, a list '45,60' or a range start:stop:step, got {text!r}") from None
    if not values:
        raise argparse.ArgumentTypeError(f"no value in {text!r}")
    return values


def _number_list(text: str, convert, example: str) -> list:
    try:
        values = [convert(v) for v in text.replace(",", " ").split()]
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected {example}, got {text!r}") from None
    if not values:
        raise argparse.ArgumentTypeError(f"expected {example}, got nothing")
    return values


def _numbers(text: str) -> list[float]:
    return _number_list(text, float, "numbers separated by spaces")


def _complex_numbers(text: str) -> list[complex]:
    return _number_list(text, lambda v: complex(v.replace("i", "j")),
                        "poles such as '0.8 0.7+0.2j 0.7-0.2j'")


def _positive_int(text: str) -> int:
    try:
        value = int(text)
    except ValueError:
        value = 0
    if value < 1:
        raise argparse.ArgumentTypeError(f"expected an integer >= 1, got {text!r}")
    return value


_ROOT_HELP = ("folder holding the session folders (each with a session.toml), searched at any "
              "depth")
_OUT_HELP = ("output folder (created; mcap/, analysis/, tables/, reports/, rerun/, run.json); "
             "it mirrors ROOT: outputs of sessions no longer in ROOT are removed")
_OUT_READ_HELP = "output folder of an earlier fes run / fes ingest"


def _verbosity(quiet: str) -> argparse.ArgumentParser:
    """Return the ``-q``/``-v`` options, for the commands that log stage decisions."""
    common = argparse.ArgumentParser(add_help=False)
    common.add_argument("-q", "--quiet", action="store_true", help=quiet)
    common.add_argument("-v", "--verbose", action="count", default=0,
                        help="log why every stage ran or was skipped")
    return common


def _quiet_only(text: str) -> argparse.ArgumentParser:
    common = argparse.ArgumentParser(add_help=False)
    common.add_argument("-q", "--quiet", action="store_true", help=text)
    return common


def _add_exec(p: argparse.ArgumentParser) -> None:
    from pipeline.params import Params

    sections = " ".join(f"[{s}]" for s in Params.SECTIONS)
    p.add_argument("--jobs", type=_positive_int, default=None,
                   help="worker processes (default: CPU count)")
    p.add_argument("--executor", choices=("local", "dask"), default="local",
                   help="local process pool (default) or a Dask cluster")
    p.add_argument("--scheduler", metavar="ADDRESS", default=None,
                   help="Dask scheduler address (tcp://host:8786); default: a LocalCluster")
    p.add_argument("--force", action="store_true", help="ignore the cache, recompute all")
    p.add_argument("--params", metavar="FILE.toml", type=Path, default=None,
                   help=f"analysis parameters overriding the defaults, by section: {sections} "
                        "(every key, its default and meaning: docs/parameters.md); checked "
                        "before anything runs")


def _add_pipeline_commands(sub) -> None:
    run_flags = _verbosity("no progress bar, no summary of successful sessions, errors only")
    p = sub.add_parser("run", parents=[run_flags], help="the whole pipeline: ROOT -> OUT",
                       description="Ingest, analyse and report every session under ROOT.")
    p.add_argument("root", metavar="ROOT", type=Path, help=_ROOT_HELP)
    p.add_argument("--out", metavar="OUT", type=Path, required=True, help=_OUT_HELP)
    _add_exec(p)

    p = sub.add_parser("ingest", parents=[run_flags], help="session folders -> OUT/mcap")
    p.add_argument("root", metavar="ROOT", type=Path, help=_ROOT_HELP)
    p.add_argument("--out", metavar="OUT", type=Path, required=True, help=_OUT_HELP)
    _add_exec(p)

    p = sub.add_parser("analyze", parents=[run_flags], help="OUT/mcap -> OUT/analysis")
    p.add_argument("out", metavar="OUT", type=Path, help=_OUT_READ_HELP)
    _add_exec(p)

    p = sub.add_parser("report", parents=[run_flags],
                       help="OUT/analysis -> OUT/tables, OUT/reports, OUT/rerun")
    p.add_argument("out", metavar="OUT", type=Path,
                   help=_OUT_READ_HELP + " that fes analyze has analysed")
    _add_exec(p)

    p = sub.add_parser("validate", parents=[_quiet_only("print failures only")],
                       help="check manifests and files without writing anything")
    p.add_argument("root", metavar="ROOT", type=Path,
                   help=_ROOT_HELP + "; or one session folder or its session.toml")
    p.add_argument("--jobs", type=_positive_int, default=None,
                   help="worker processes (default: CPU count)")


def build_parser() -> argparse.ArgumentParser:
    """Build the ``fes`` argument parser (DESIGN.md section 6)."""
    from pipeline import __version__

    parser = argparse.ArgumentParser(
        prog="fes", description="Batch analysis of functional electrical stimulation sessions.",
        epilog="Exit status: 0 success, 1 some session failed (the others completed), "
               "2 usage error.")
    parser.add_argument("--version", action="version", version=f"fes {__version__}")
    sub = parser.add_subparsers(dest="command", required=True, metavar="COMMAND")
    _add_pipeline_commands(sub)

    p = sub.add_parser("init", help="draft a commented session.toml from a session folder's files")
    p.add_argument("folder", metavar="FOLDER", type=Path,
                   help="a session folder holding controller logs (and captures); its "
                        "session.toml is written there, never over an existing one")

    p = sub.add_parser("view", help="open a session MCAP in the Rerun viewer (needs a display)")
    p.add_argument("mcap", metavar="MCAP", type=Path, help="OUT/mcap/<volunteer>/<session>.mcap")
    p.add_argument("--save", metavar="FILE.rrd", type=Path, default=None,
                   help="write a Rerun recording instead of opening the viewer (no display "
                        "needed; open it later with: rerun FILE.rrd)")

    p = sub.add_parser("simulate", parents=[_quiet_only("print nothing on success")],
                       help="write a simulated cohort")
    p.add_argument("--cohort", choices=COHORTS, required=True,
                   help="which cohort: souza2019 (the source's protocol, 16 sessions of 11 "
                        "volunteers, each leg calibrated to its trials), souza2019-trials (the "
                        "same, every trial on a leg of its own), example (the "
                        "2 sessions in datasets/example), elbow")
    p.add_argument("--out", metavar="DIR", type=Path, required=True,
                   help="folder to write the session folders into (created; must not be a file)")
    p.add_argument("--seed", type=int, default=_DEFAULT_SEED,
                   help=f"seed of every random draw (default {_DEFAULT_SEED}: with it, "
                        "--cohort example reproduces datasets/example byte for byte)")
    p.add_argument("--law", choices=("ip", "pi", "isa"), default=None,
                   help="souza2019 only: the control law the stimulator runs (default: the law "
                        "the twin's calibration selected; docs/simulation.md)")

    p = sub.add_parser("design", help="controller design")
    design = p.add_subparsers(dest="design", required=True, metavar="METHOD")

    p = design.add_parser("pi", help="PI by the frequency-response method")
    p.add_argument("--kp", type=float, required=True, help="plant gain, deg/Vpp")
    p.add_argument("--tp", type=float, required=True, help="plant time constant, s")
    p.add_argument("--delay", type=float, default=None, help="plant dead time, s")
    p.add_argument("--pm", type=parse_range, default=None, metavar="45:90:5",
                   help="phase margins, degrees")
    p.add_argument("--wc-tp", type=parse_range, default=None, metavar="1.5:4:0.5",
                   help="crossover frequency times Tp")
    p.add_argument("--kc-max", type=float, default=None, help="cap on Kc")
    p.add_argument("--delay-free", action="store_true",
                   help="the source's formulas without the delay (margins still on the delayed "
                        "plant)")
    p.add_argument("--json", action="store_true", help="print one JSON object")

    p = design.add_parser("rst", help="RST by pole placement")
    p.add_argument("--a", type=_numbers, required=True, metavar='"1 -1.46 0.50"',
                   help="A(q^-1), ascending powers")
    p.add_argument("--b", type=_numbers, required=True, metavar='"0 -0.16 -0.17"',
                   help="B(q^-1) with its delay as leading zeros, ascending powers")
    closed = p.add_mutually_exclusive_group(required=True)
    closed.add_argument("--poles", type=_complex_numbers, metavar='"0.8 0.7+0.2j 0.7-0.2j"',
                        help="closed-loop poles (z-plane)")
    closed.add_argument("--p", type=_numbers, metavar='"1 -1.88 0.97 -0.08"',
                        help="closed-loop polynomial P(q^-1), ascending powers")
    p.add_argument("--integrator", action=argparse.BooleanOptionalAction, default=None,
                   help="impose an integrator in S (library default: yes)")
    p.add_argument("--json", action="store_true", help="print one JSON object")

    return parser


def _load_params(path: Path | None):
    """Read ``--params FILE.toml`` into checked :class:`~pipeline.params.Params` (usage error if not)."""
    from pipeline.params import Params, ParamsError

    if path is None:
        return Params()
    import tomllib

    try:
        with open(path, "rb") as fh:
            overrides = tomllib.load(fh)
        return Params.from_overrides(overrides, source=f"--params {path}")
    except OSError as exc:
        raise _Usage(f"--params {path}: {exc.strerror}") from None
    except tomllib.TOMLDecodeError as exc:
        raise _Usage(f"--params {path}: not valid TOML: {exc}") from None
    except ParamsError as exc:
        raise _Usage(str(exc)) from None


def _run_command(args, *, root, out, stages, record_name) -> int:
    from pipeline import run

    params = _load_params(getattr(args, "params", None))
    report = run.run(root, out, stages=stages, jobs=args.jobs, executor=args.executor,
                     scheduler=args.scheduler, force=args.force, progress=not args.quiet,
                     record_name=record_name, params=params)
    print(run.format_summary(report, failures_only=args.quiet), file=sys.stderr)
    return EXIT_FAILED if report.exit_code else EXIT_OK


def _cmd_run(args) -> int:
    from pipeline import run

    code = _run_command(args, root=args.root, out=args.out, stages=run.ALL_STAGES,
                        record_name="run.json")
    if not args.quiet:
        print(f"reports: {args.out / 'reports' / 'index.html'}", file=sys.stderr)
    return code


def _cmd_ingest(args) -> int:
    return _run_command(args, root=args.root, out=args.out, stages=("ingest",),
                        record_name="ingest.json")


def _cmd_analyze(args) -> int:
    return _run_command(args, root=None, out=args.out, stages=("analyze",),
                        record_name="analyze.json")


def _cmd_report(args) -> int:
    return _run_command(args, root=None, out=args.out,
                        stages=("rerun", "figures", "tables", "report"),
                        record_name="report.json")


def _cmd_validate(args) -> int:
    from pipeline import run

    results = run.validate(args.root, jobs=args.jobs, progress=not args.quiet)
    for r in results:
        for w in r.warnings:
            print(f"{r.path}: warning: {w}", file=sys.stderr)
        if r.status == "failed":
            print(r.error, file=sys.stderr)
        elif not args.quiet:
            print(f"{r.path}: ok", file=sys.stderr)
    failed = sum(r.status == "failed" for r in results)
    print(f"{len(results)} session(s) checked, {failed} failed", file=sys.stderr)
    return EXIT_FAILED if failed else EXIT_OK


def _cmd_init(args) -> int:
    from pipeline._io import atomic_write_text
    from pipeline.errors import FormatError
    from pipeline.init import draft_manifest
    from pipeline.session import MANIFEST_NAME

    folder = args.folder
    if not folder.is_dir():
        raise _Usage(f"{folder}: no such folder (give the session folder holding the logs)")
    target = folder / MANIFEST_NAME
    if target.exists():
        raise _Usage(f"{target} exists; fes init never overwrites it (move it away to draft anew, "
                     f"or check it with: fes validate {folder})")
    try:
        draft = draft_manifest(folder)
    except FormatError as exc:
        raise _Usage(f"{exc} (fes init reads the logs directly inside FOLDER)") from None
    atomic_write_text(target, draft.text)
    for note in draft.notes:
        print(f"note: {note}", file=sys.stderr)
    print(f"wrote {target} ({len(draft.trials)} trial(s)); check it, then: fes validate {folder}")
    return EXIT_OK


def _has_display() -> bool:
    """Whether a viewer window can open here (X11 or Wayland on Linux; always elsewhere)."""
    import os

    if not sys.platform.startswith("linux"):
        return True
    return bool(os.environ.get("DISPLAY") or os.environ.get("WAYLAND_DISPLAY"))


def _cmd_view(args) -> int:
    if not args.mcap.is_file():
        raise _Usage(f"{args.mcap}: no such file" if not args.mcap.exists()
                     else f"{args.mcap}: not a file (expected OUT/mcap/<volunteer>/<session>.mcap)")
    if args.save is None and not _has_display():
        raise _Usage("no display to open the Rerun viewer on (DISPLAY and WAYLAND_DISPLAY are "
                     f"unset); write a recording instead: fes view {args.mcap} --save FILE.rrd")
    if args.save is not None and args.save.is_dir():
        raise _Usage(f"--save {args.save}: is a folder; give a file name ending in .rrd")
    from pipeline.viz.rerun import view_session

    written = view_session(args.mcap, save=args.save)
    if written is not None:
        print(f"wrote {written} (open it with: rerun {written})", file=sys.stderr)
    return EXIT_OK


def _cmd_simulate(args) -> int:
    if args.out.exists() and not args.out.is_dir():
        raise _Usage(f"--out {args.out}: is a file; --out is the folder to write the cohort into")
    from pipeline.simulate import simulate_cohort

    if args.law is not None and args.cohort not in SOUZA2019_COHORTS:
        raise _Usage("--law applies to --cohort souza2019 and souza2019-trials only")
    kwargs = {} if args.law is None else {"law": args.law}
    simulate_cohort(args.cohort, args.out, seed=args.seed, **kwargs)
    if not args.quiet:
        print(f"cohort {args.cohort} (seed {args.seed}) written to {args.out}", file=sys.stderr)
    return EXIT_OK


def _cmd_design_pi(args) -> int:
    from pipeline.design.pi import design_pi

    kwargs = {k: v for k, v in (("pm_deg", args.pm), ("wc_tp", args.wc_tp),
                                ("kc_max", args.kc_max), ("delay_s", args.delay))
              if v is not None}
    try:
        result = design_pi(args.kp, args.tp, basis="delay_free" if args.delay_free else "delayed",
                           **kwargs)
    except ValueError as exc:
        raise _Usage(str(exc)) from exc
    _print_design(result, as_json=args.json)
    return EXIT_OK


def _print_design(result, *, as_json: bool) -> None:
    from pipeline._io import to_jsonable

    print(json.dumps(to_jsonable(result.to_dict()), allow_nan=False) if as_json
          else result.to_text())


def _cmd_design_rst(args) -> int:
    from pipeline.design.rst import design_rst, poly_from_poles

    kwargs = {} if args.integrator is None else {"integrator": args.integrator}
    try:
        p = args.p if args.p is not None else poly_from_poles(args.poles)
        result = design_rst(args.a, args.b, p, **kwargs)
    except ValueError as exc:
        raise _Usage(str(exc)) from exc
    _print_design(result, as_json=args.json)
    return EXIT_OK


class _Usage(Exception):
    """Bad values the parser cannot see (exit status 2)."""


_COMMANDS = {"run": _cmd_run, "ingest": _cmd_ingest, "analyze": _cmd_analyze,
             "report": _cmd_report, "validate": _cmd_validate, "init": _cmd_init, "view": _cmd_view,
             "simulate": _cmd_simulate, "pi": _cmd_design_pi, "rst": _cmd_design_rst}


def main(argv: list[str] | None = None) -> int:
    """Entry point of the ``fes`` console script; returns the exit status."""
    parser = build_parser()
    args = parser.parse_args(argv)
    _configure_logging(quiet=getattr(args, "quiet", False), verbose=getattr(args, "verbose", 0))
    command = args.design if args.command == "design" else args.command
    from pipeline.run import UsageError

    try:
        return _COMMANDS[command](args)
    except (UsageError, _Usage) as exc:
        print(f"fes {args.command}: error: {exc}", file=sys.stderr)
        return EXIT_USAGE
    except KeyboardInterrupt:
        print("interrupted", file=sys.stderr)
        return 130


if __name__ == "__main__":
    sys.exit(main())
