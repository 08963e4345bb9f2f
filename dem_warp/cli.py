"""The `dem-warp` command: run a scene, summarise an output file, render a frame.

    dem-warp run SCENE [--devices N|LIST] [--selection grid|prefix] [--steps N] [--out DIR]
                       [--set key.path=value ...] [--restart FILE] [--quiet] [--overwrite]
    dem-warp info FILE
    dem-warp render RUN [--frame K] [--slice AXIS=LO:HI] [--frames START:STOP[:STEP]] [--fps N] [-o FILE]

Exit status: 0 done, 2 bad input (scene, options, files), 3 unstable run, 130 / 143 stopped by
SIGINT / SIGTERM (after a checkpoint). Every error is one line on stderr, never a traceback.
"""

from __future__ import annotations

import argparse
import sys

EXIT_INPUT, EXIT_UNSTABLE = 2, 3


class _Parser(argparse.ArgumentParser):
    def error(self, message):  # argparse's own exit status is 2 as well; keep one line + usage hint
        self.exit(EXIT_INPUT, f"dem-warp: error: {message} (see {self.prog} --help)\n")


def _steps(text: str) -> int:
    try:
        n = int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"invalid step count {text!r}: expected an integer >= 0") from None
    if n < 0:
        raise argparse.ArgumentTypeError(f"invalid step count {text!r}: expected an integer >= 0")
    return n


def build_parser() -> argparse.ArgumentParser:
    from . import __version__

    p = _Parser(prog="dem-warp", description="Multi-device DEM granular simulation in NVIDIA Warp.")
    p.add_argument("--version", action="version", version=f"dem_warp {__version__}")
    sub = p.add_subparsers(dest="command", metavar="COMMAND", parser_class=_Parser)
    sub.required = True

    r = sub.add_parser("run", help="run a scene file into a run folder",
                       description="Run SCENE and write traj.h5 (H5MD), traj.xdmf, traj.pvsm, checkpoint.h5, scene.toml, "
                       "summary.json and log.txt into the run folder (default runs/<scene name>, or output.dir).")
    r.add_argument("scene", nargs="?", metavar="SCENE", help="scene TOML file (optional with --restart)")
    r.add_argument("--devices", metavar="N|LIST", help="slab count (2, on the scene's devices.kind: auto picks CUDA "
                   "when there is a GPU) or Warp device names (cpu, cpu,cpu, cuda:0,cuda:1)")
    r.add_argument("--selection", choices=("grid", "prefix"), help="ghost selection method")
    r.add_argument("--steps", type=_steps, metavar="N", help="total steps (sets simulation.steps)")
    r.add_argument("--out", metavar="DIR", help="run folder (default: output.dir or runs/<scene name>)")
    r.add_argument("--set", dest="overrides", action="append", default=[], metavar="KEY.PATH=VALUE",
                   help="override a scene value before it is validated, e.g. --set material.friction=0.3 "
                   "(repeatable, applied in order; --devices, --steps and --selection apply after; keys: dem-warp keys)")
    r.add_argument("--restart", metavar="FILE", help="continue from a checkpoint.h5 (bit-for-bit)")
    r.add_argument("--quiet", action="store_true", help="no progress or summary on stdout")
    r.add_argument("--overwrite", action="store_true", help="replace an existing run in the run folder")

    i = sub.add_parser("info", help="summarise a traj.h5, run folder or checkpoint.h5")
    i.add_argument("file", metavar="FILE")

    sub.add_parser("keys", help="print the scene key reference (every section and key: meaning, unit, default, "
                   "allowed values, example)")

    d = sub.add_parser("render", help="write a PNG of one frame (needs matplotlib)")
    d.add_argument("run", metavar="RUN", help="run folder or traj.h5")
    d.add_argument("--frame", type=int, default=-1, metavar="K", help="frame index (default -1: the last)")
    d.add_argument("-o", "--output", metavar="FILE",
                   help="output file (default RUN/frame_KKKKK.png, or RUN/traj.gif with --frames)")
    d.add_argument("--slice", dest="cut", metavar="AXIS=LO:HI",
                   help="only the spheres reaching into LO <= AXIS <= HI, seen face-on (e.g. y=0.01:0.012)")
    d.add_argument("--frames", nargs="?", const=":", metavar="START:STOP[:STEP]",
                   help="an animation of these frames (all without a value): .gif, or .mp4 with ffmpeg")
    d.add_argument("--fps", type=float, default=10.0, metavar="N", help="animation frames per second (default 10)")
    return p


def _fail(message: str, code: int = EXIT_INPUT) -> int:
    print(f"dem-warp: error: {message}", file=sys.stderr, flush=True)
    return code


def _quiet_warp():
    from ._warp import wp

    wp.config.log_level = wp.LOG_ERROR  # no init banner or module-load lines in the run's output


def main(argv: list[str] | None = None) -> int:
    argv = sys.argv[1:] if argv is None else list(argv)
    try:
        args = build_parser().parse_args(argv)
    except SystemExit as e:  # --help / --version (0) or a bad command line (2), already printed
        return e.code if isinstance(e.code, int) else EXIT_INPUT
    from . import mpi

    if mpi.launched() and args.command == "run":
        try:
            return mpi.guard(lambda: _dispatch(args, argv))
        except ImportError:
            return _fail("dem-warp was started by mpirun but mpi4py is not installed: pip install 'dem-warp[mpi]'")
    try:
        return _dispatch(args, argv)
    except KeyboardInterrupt:
        return _fail("interrupted", 130)


def _dispatch(args, argv) -> int:
    """One command. `info` and `keys` import neither Warp nor the engine: only what they read."""
    from .scene import SceneError

    try:
        if args.command == "keys":
            from .scene import reference

            print(reference())
            return 0
        if args.command == "info":
            from .report import info

            print(info(args.file))
            return 0
        if args.command == "render":
            from .report import render

            print(render(args.run, args.frame, args.output, cut=args.cut, frames=args.frames, fps=args.fps))
            return 0
        if args.command == "run":
            return _run(args, argv)
    except (SceneError, FileNotFoundError, ValueError) as e:
        return _fail(str(e))
    except RuntimeError as e:  # render without matplotlib
        return _fail(str(e))
    except OSError as e:  # unreadable or unwritable files
        return _fail(_os_message(e))
    return _fail(f"unknown command {args.command!r}")


def _run(args, argv) -> int:
    _quiet_warp()
    from .io import CheckpointError
    from .monitor import StabilityError
    from .runner import RunOptions, UsageError, execute

    opts = RunOptions(scene=args.scene, devices=args.devices, selection=args.selection, steps=args.steps,
                      out=args.out, overrides=args.overrides, restart=args.restart, quiet=args.quiet,
                      overwrite=args.overwrite, command=["dem-warp", *argv])
    try:
        return execute(opts)
    except (UsageError, CheckpointError) as e:
        return _fail(str(e))
    except StabilityError as e:
        return _fail(str(e), EXIT_UNSTABLE)


def _os_message(e: OSError) -> str:
    """"PATH: what went wrong" rather than Python's "[Errno 2] ... : 'PATH'"."""
    if e.filename is not None and e.strerror:
        return f"{e.filename}: {e.strerror}"
    return str(e)


if __name__ == "__main__":
    sys.exit(main())
