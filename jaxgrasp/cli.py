"""Command line: ``jaxgrasp solve CONFIG.toml --out DIR``, ``jaxgrasp verify DIR``, ``jaxgrasp export DIR --out TABLE.json``.

Errors in the input end with a one-line message on stderr and exit code 2 (no
traceback); an infeasible scenario is a row of the output, not an error.
"""

from __future__ import annotations

import argparse
import atexit
import os
import sys
from pathlib import Path


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="jaxgrasp", description=__doc__.splitlines()[0])
    sub = p.add_subparsers(dest="command", required=True)
    s = sub.add_parser("solve", help="optimise the contact forces of every stage of one fruit")
    s.add_argument("config", help="TOML config ([fruit], [contacts], [[stages]], [objective], [solver], [hand])")
    s.add_argument("--out", required=True, help="output directory (created if missing)")
    s.add_argument("--force", action="store_true", help="replace --out if it holds another run's results")
    s.add_argument("--no-certificate", action="store_true", help="skip the SOCP certificate (faster)")
    s.add_argument("--quiet", action="store_true", help="print nothing but errors")
    w = sub.add_parser("sweep", help="solve a [sweep] grid or sample of scenarios in checkpointed chunks")
    w.add_argument("config", help="a solve config with a [sweep] section")
    w.add_argument("--out", required=True, help="output directory")
    w.add_argument("--resume", action="store_true", help="continue an interrupted sweep in --out")
    w.add_argument("--force", action="store_true", help="replace --out if it holds another run's results")
    w.add_argument("--chunk", type=int, default=None, help="rows per compiled call (default: [sweep] chunk, or by device)")
    w.add_argument("--no-certificate", action="store_true", help="skip the SOCP certificate")
    w.add_argument("--devices", default=None, help="split each chunk over 'all' or N local devices (default 1)")
    w.add_argument("--merge", action="store_true",
                   help="write the tables of a multi-process sweep from its checkpoints (one process, no solving)")
    w.add_argument("--coordinator", help="HOST:PORT of process 0, for a multi-process sweep (jax.distributed)")
    w.add_argument("--num-processes", type=int, help="number of processes of a multi-process sweep")
    w.add_argument("--process-id", type=int, help="this process's id, 0 … num-processes − 1")
    w.add_argument("--distributed", action="store_true",
                   help="initialise jax.distributed from the cluster launcher's environment (SLURM)")
    w.add_argument("--quiet", action="store_true")
    v = sub.add_parser("validate", help="simulate every feasible row of a solve/sweep output in MuJoCo MJX")
    v.add_argument("run_dir")
    v.add_argument("--batch", type=int, default=256, help="rows per vmapped MJX call")
    v.add_argument("--fingertips", action="store_true",
                   help="simulate free fingertips even when the run has a [hand] (default: the hand itself)")
    v.add_argument("--quiet", action="store_true")
    t = sub.add_parser("trial", help="simulated field trials: optimised vs constant-force vs position control")
    t.add_argument("config", help="a solve config with a fixed layout and an optional [trial] section")
    t.add_argument("--out", required=True, help="output directory (trials.csv, trials.md, trials.json, trials.png)")
    t.add_argument("--trials", type=int, default=None, help="number of peaches (default: [trial] trials, 200)")
    t.add_argument("--force", action="store_true", help="replace --out if it holds another run's results")
    t.add_argument("--quiet", action="store_true")
    for cmd in (s, w, v, t):
        cmd.add_argument("--no-compile-cache", action="store_true",
                         help="do not use JAX's persistent compilation cache (default: on, in ~/.cache/jaxgrasp/jax)")
    c = sub.add_parser("verify", help="check every certificate of a solve/sweep output with an independent checker")
    c.add_argument("run_dir", help="a directory written by `jaxgrasp solve` or `jaxgrasp sweep` (with certificates.npz)")
    c.add_argument("--json", help="also write the report to this JSON file")
    c.add_argument("--quiet", action="store_true")
    e = sub.add_parser("export", help="turn a solve/sweep output into the hand driver's force table")
    e.add_argument("run_dir", help="a directory written by `jaxgrasp solve` or `jaxgrasp sweep`")
    e.add_argument("--out", required=True, help="force table JSON to write")
    e.add_argument("--fingers", help="comma-separated finger per contact (default: the config's [hand] fingers, "
                                     "else thumb,index,middle,…)")
    e.add_argument("--allow-unvalidated", action="store_true",
                   help="export a run that `jaxgrasp validate` has not checked (recorded in the table; the driver "
                        "then needs --allow-unvalidated too)")
    e.add_argument("--allow-non-robust", action="store_true",
                   help="export min-Ψ plans of a config without [robust] (recorded in the table; the driver then "
                        "needs --allow-non-robust too)")
    e.add_argument("--force", action="store_true", help="replace a table exported from another run")
    e.add_argument("--quiet", action="store_true", help="print nothing but errors")
    return p


def compile_cache(enabled: bool = True):
    """JAX's persistent compilation cache for this process, so that a re-run, a resume and the next chunk
    reuse compiled programs: ``$JAX_COMPILATION_CACHE_DIR`` if set, else ``$XDG_CACHE_HOME/jaxgrasp/jax``
    (``~/.cache/jaxgrasp/jax``). ``--no-compile-cache`` or ``JAXGRASP_COMPILE_CACHE=0`` turns it off.
    Every compilation is kept, however short (a run's few hundred small ones add up to seconds), and the
    programs' lowerings go to its ``exported/`` (:mod:`jaxgrasp.programs`). Returns the directory used, or None."""
    if not enabled or os.environ.get("JAXGRASP_COMPILE_CACHE", "1") == "0":
        return None
    path = os.environ.get("JAX_COMPILATION_CACHE_DIR") or os.path.join(
        os.environ.get("XDG_CACHE_HOME") or os.path.expanduser("~/.cache"), "jaxgrasp", "jax")
    try:
        os.makedirs(path, exist_ok=True)
    except OSError:
        return None  # an unwritable cache only costs time
    import jax

    jax.config.update("jax_compilation_cache_dir", path)
    jax.config.update("jax_persistent_cache_min_compile_time_secs", 0)
    return path


def _config(path):
    """The checked config, before JAX is imported (bad input fails fast); its errors are config errors."""
    from .pipeline.config import ConfigError, load_config

    try:
        return load_config(path)
    except ConfigError as e:
        raise _ConfigFileError(str(e)) from None


class _ConfigFileError(Exception):
    pass


def main(argv=None) -> int:
    args = build_parser().parse_args(argv)
    from .pipeline.config import ConfigError

    log = (lambda *a, **k: None) if args.quiet else print
    if args.command in ("solve", "sweep", "validate", "trial"):
        compile_cache(not args.no_compile_cache)
    try:
        if args.command == "solve":
            cfg = _config(args.config)
            if "sweep" in cfg.source:
                log(f"jaxgrasp solve: {args.config} has a [sweep] section, which solve ignores: it plans the [fruit] "
                    "as given (run `jaxgrasp sweep` for the sweep)")
            from .pipeline.sweep import run_solve

            run_solve(cfg, args.out, certificate=False if args.no_certificate else None, force=args.force, log=log)
        elif args.command == "sweep":
            cfg = _config(args.config)
            from .pipeline.distributed import initialize
            from .pipeline.sweep import run_sweep

            initialize(args.coordinator, args.num_processes, args.process_id, args.distributed)
            run_sweep(cfg, args.out, resume=args.resume, chunk=args.chunk, devices=args.devices, merge=args.merge,
                      certificate=False if args.no_certificate else None, force=args.force, log=log)
        elif args.command == "validate":
            from .sim.validate import run_validate

            run_validate(args.run_dir, batch=args.batch, fingertips=args.fingertips, log=log)
        elif args.command == "trial":
            cfg = _config(args.config)
            from .sim.trial import run_trial

            run_trial(cfg, args.out, trials=args.trials, force=args.force, log=log)
        elif args.command == "verify":
            from .verify import verify_run

            report = verify_run(args.run_dir, log=log)
            if args.json:
                from .pipeline.outputs import write_json

                write_json(Path(args.json), report, indent=1)
            if not report["ok"]:
                return 1
        elif args.command == "export":
            from .pipeline.export import export_table

            fingers = args.fingers.split(",") if args.fingers else None
            t = export_table(args.run_dir, args.out, fingers, allow_unvalidated=args.allow_unvalidated,
                             allow_non_robust=args.allow_non_robust, force=args.force)
            usable = sum(r["status"] == "feasible" and r["validation"] in ("held", "unvalidated") for r in t["rows"])
            flags = [f"{k.replace('_', '-')} (flagged)" for k, v in t["allowed"].items() if v]
            log(f"wrote {args.out}: {len(t['rows'])} rows ({usable} the driver may use), channels {t['channels']}, "
                f"keys {t['keys']}" + (f"; {', '.join(flags)}" if flags else ""))
    except _ConfigFileError as e:
        print(f"jaxgrasp: config error: {e}", file=sys.stderr)
        return 2
    except ConfigError as e:  # inputs other than the config file: directories, run files, options
        print(f"jaxgrasp: error: {e}", file=sys.stderr)
        return 2
    except ValueError as e:  # other input validation (hand files, ...)
        print(f"jaxgrasp: error: {e}", file=sys.stderr)
        return 2
    except OSError as e:
        print(f"jaxgrasp: error: {e}", file=sys.stderr)
        return 2
    return 0


def entry() -> None:
    """The ``jaxgrasp`` command: :func:`main`, then the process ends without the interpreter's teardown of its
    modules and XLA's runtime (about 1 s on a 2-core CPU, after every file is written). What a normal exit does
    first is done: the exit handlers run and the standard streams are flushed. An exception is raised as usual."""
    code = main()
    atexit._run_exitfuncs()  # logging's flush, jax.distributed's shutdown, …
    for stream in (sys.stdout, sys.stderr):
        try:
            stream.flush()
        except (OSError, ValueError):  # a closed pipe: nothing more to say there
            pass
    os._exit(code)


if __name__ == "__main__":
    entry()
