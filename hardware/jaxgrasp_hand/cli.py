"""``jaxgrasp-hand``: emulate a hand, read its state, grasp one stage or run a whole pick from a force table."""

from __future__ import annotations

import argparse
import sys
import time

FRUIT_FLAGS = (("friction", "measured friction coefficient"), ("mass", "measured fruit mass, kg"),
               ("grasp-limit", "the fruit's grasp limit f_g, N"), ("manipulation-limit", "the fruit's f_m, N"),
               ("min-normal", "the plan's smallest normal force, N"),
               ("aspect-ratio", "an ellipsoid's c / a (or give --semi-axes)"),
               ("equatorial-ratio", "an ellipsoid's b / a (or give --semi-axes)"),
               ("wrench-scale", "the sweep's stage-load scale of the plan to use"),
               ("lat-offset-deg", "the sweep's layout latitude offset of the plan to use"),
               ("lon-offset-deg", "the sweep's layout longitude offset of the plan to use"))


def _table_args(g: argparse.ArgumentParser) -> None:
    g.add_argument("table")
    size = g.add_mutually_exclusive_group(required=True)
    size.add_argument("--radius", type=float, help="measured fruit radius (m) of a sphere's table")
    size.add_argument("--semi-axes", help="an ellipsoid's measured semi-axes (m): 'a,c' (equatorial and along the "
                                          "stem: half the caliper's widths) or 'a,b,c'")
    for flag, text in FRUIT_FLAGS:
        g.add_argument(f"--{flag}", type=float, default=None,
                       help=f"{text} (needed when the table varies it; else checked against the table's range)")
    g.add_argument("--calibration", required=True, help="per-finger calibration JSON")
    g.add_argument("--port", help="serial port (not needed with --dry-run)")
    g.add_argument("--hand-id", type=int, default=1)
    g.add_argument("--ceiling", type=float, default=None, help="hard force ceiling (N), at most the driver's 10 N")
    g.add_argument("--speed", type=int, default=25,
                   help="closing speed 1..1000; refused where its overshoot would pass a limit, or above the speed "
                        "the table was planned for (default 25)")
    g.add_argument("--mode", choices=("interpolate", "nearest"), default="interpolate")
    g.add_argument("--allow-unvalidated", action="store_true",
                   help="use rows exported with --allow-unvalidated (not checked in simulation)")
    g.add_argument("--allow-non-robust", action="store_true",
                   help="use min-Ψ rows exported with --allow-non-robust (on the friction cones' edge)")
    g.add_argument("--dry-run", action="store_true", help="print the exact bytes instead of sending them")


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="jaxgrasp-hand", description=__doc__)
    sub = p.add_subparsers(dest="command", required=True)
    e = sub.add_parser("emulate", help="serve an emulated RH56 on a pseudo-terminal until interrupted")
    e.add_argument("--hand-id", type=int, default=1)
    e.add_argument("--contact-angle", type=int, default=600, help="angle units where each finger meets the fruit")
    e.add_argument("--seconds", type=float, default=None, help="stop after this long (default: run until Ctrl-C)")
    s = sub.add_parser("status", help="read angles, forces, status, errors and temperatures")
    s.add_argument("--port", required=True)
    s.add_argument("--hand-id", type=int, default=1)
    g = sub.add_parser("grasp", help="apply one stage of a force table")
    _table_args(g)
    g.add_argument("--stage", required=True)
    k = sub.add_parser("pick", help="a whole pick: every stage of a force table in order, without letting go")
    _table_args(k)
    k.add_argument("--stages", default=None, help="comma-separated stages, in order (default: the table's, all)")
    k.add_argument("--pause", type=float, default=0.0,
                   help="seconds to hold each stage before the next (the robot's motion), default 0")
    k.add_argument("--step", action="store_true", help="wait for Enter before each next stage")
    k.add_argument("--release", action="store_true", help="open the hand after the last stage")
    r = sub.add_parser("release", help="open every finger")
    r.add_argument("--port", required=True)
    r.add_argument("--hand-id", type=int, default=1)
    return p


def _measured(table, args) -> tuple[float, dict]:
    """The fruit's radius and the other inputs given, as the table keys them."""
    given = {flag.replace("-", "_"): getattr(args, flag.replace("-", "_")) for flag, _ in FRUIT_FLAGS}
    if args.semi_axes is None:
        if table.shape == "ellipsoid":
            raise ValueError("--radius: the table is for an ellipsoid, planned by its semi-axes; give --semi-axes "
                             "a,c (or a,b,c) as measured, in metres")
        return args.radius, given
    try:
        axes = [float(v) for v in args.semi_axes.split(",")]
    except ValueError:
        raise ValueError(f"--semi-axes {args.semi_axes!r}: two or three numbers in metres, e.g. 0.041,0.037") from None
    shape = table.measured_from_semi_axes(axes)
    for key in ("aspect_ratio", "equatorial_ratio"):
        if given[key] is not None:
            raise ValueError(f"--{key.replace('_', '-')}: set by --semi-axes; give one of them")
        given[key] = shape[key]
    return shape["radius"], given


def _check_speed(table, speed):
    from .safety import SafetyError

    if table.closing_speed is not None and speed > table.closing_speed:
        raise SafetyError(f"--speed {speed}: the table was planned for closing at speed {table.closing_speed} "
                          f"or slower (its headroom covers that overshoot, not this one); use --speed "
                          f"{table.closing_speed} or lower, or plan again with [robust] closing_speed = {speed}")


def _describe(sel) -> str:
    rows = " and ".join(f"r {r['radius']:.4g} m ({w:.2f})" for r, w in zip(sel.rows, sel.weights))
    return (f"stage {sel.stage}: planned normal forces (N) " + ", ".join(f"{k} {v:.3f}" for k, v in sel.forces.items())
            + f"; limit {sel.grasp_limit:g} N; from {rows}")


def main(argv=None) -> int:
    args = build_parser().parse_args(argv)

    from .driver import RH56, CommError, GraspError
    from .protocol import ProtocolError
    from .safety import HARD_CEILING_N, Calibration, SafetyError
    from .table import ForceTable

    try:
        if args.command == "emulate":
            from .emulator import EmulatedHand

            hand = EmulatedHand(hand_id=args.hand_id, contact_angle=[args.contact_angle] * 6).start()
            print(hand.port, flush=True)
            try:
                t0 = time.monotonic()
                while args.seconds is None or time.monotonic() - t0 < args.seconds:
                    time.sleep(0.1)
            except KeyboardInterrupt:
                pass
            hand.stop()
        elif args.command == "status":
            from .protocol import CHANNELS, STATUS_NAMES

            with RH56(args.port, hand_id=args.hand_id) as hand:
                cols = [("angle (0 closed … 1000 open)", hand.angles()), ("force (sensor units)", hand.force_units()),
                        ("current (mA)", hand.currents()), ("status", [STATUS_NAMES.get(v, f"code {v}")
                                                                       for v in hand.status()]),
                        ("error code", hand.errors()), ("temperature (°C)", hand.temperatures())]
            print(f"{'channel':<15}" + "".join(f"{name:>30}" for name, _ in cols))
            for i, ch in enumerate(CHANNELS):
                print(f"{ch:<15}" + "".join(f"{str(v[i]):>30}" for _, v in cols))
        elif args.command == "release":
            with RH56(args.port, hand_id=args.hand_id) as hand:
                hand.release()
            print("opened every finger")
        elif args.command in ("grasp", "pick"):
            table = ForceTable.load(args.table)
            cal = Calibration.load(args.calibration)
            _check_speed(table, args.speed)
            names = [args.stage] if args.command == "grasp" else (
                args.stages.split(",") if args.stages else table.stages())
            radius, given = _measured(table, args)
            sels = [table.select(radius, name, args.mode, allow_unvalidated=args.allow_unvalidated,
                                 allow_non_robust=args.allow_non_robust, **given)
                    for name in names]  # every stage chosen before anything is sent
            for sel in sels:
                print(_describe(sel))
            ceiling = HARD_CEILING_N if args.ceiling is None else args.ceiling
            with RH56(args.port, hand_id=args.hand_id, dry_run=args.dry_run) as hand:
                if args.command == "grasp":
                    results = [hand.grasp(sels[0].forces, cal, sels[0].grasp_limit, hard_ceiling_n=ceiling,
                                          speed=args.speed)]
                else:
                    def between(done, nxt):
                        print(f"stage {done}: held", flush=True)
                        if args.step:
                            input(f"press Enter for stage {nxt} (Ctrl-C stops, the grip kept) ")
                        elif args.pause > 0:
                            time.sleep(args.pause)

                    results = hand.pick([(s.stage, s.forces, s.grasp_limit) for s in sels], cal,
                                        hard_ceiling_n=ceiling, speed=args.speed, between=between)
                    if args.release and not args.dry_run:
                        hand.release()
            for sel, measured in zip(sels, results):
                if measured is not None:
                    print(f"stage {sel.stage}: measured forces (N): "
                          + ", ".join(f"{k} {v:.3f}" for k, v in measured.items()))
    except (SafetyError, ValueError, CommError, GraspError, ProtocolError, OSError) as e:
        print(f"jaxgrasp-hand: {type(e).__name__}: {e}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print("jaxgrasp-hand: stopped; nothing more was sent (the fingers hold where they are)", file=sys.stderr)
        return 130
    return 0


if __name__ == "__main__":
    sys.exit(main())
