"""The ``teleop-vf`` command line.

Each subcommand imports what it needs when it runs, so ``field`` and ``bench`` never pay for
(or depend on) pydrake. Bad input exits with status 2 and one line naming the problem.
"""

from __future__ import annotations

import argparse
import sys
from collections.abc import Sequence
from pathlib import Path


class UsageError(Exception):
    """A command-line problem reported as one line with exit status 2."""


class _Parser(argparse.ArgumentParser):
    def error(self, message: str) -> None:  # one line, status 2
        raise UsageError(f"{self.prog}: {message}")


def _input_errors() -> tuple[type[BaseException], ...]:
    from .cloud import CloudError
    from .data import DataError
    from .diffusion import DiffusionError
    from .fields import FieldError
    from .regions import RegionError
    from .spec import SpecError

    return (CloudError, DataError, DiffusionError, FieldError, RegionError, SpecError)


def _cmd_field(args: argparse.Namespace) -> int:
    import time

    from .cloud import read_cloud
    from .pipeline import compute_field, write_result
    from .spec import load_spec

    out = Path(args.out)
    if out.suffix.lower() not in (".npz", ".ply"):
        raise UsageError(f"--out {out}: unsupported output format (use .npz or .ply)")
    if not out.parent.is_dir():
        raise UsageError(f"--out {out}: the folder {out.parent} does not exist")
    spec = load_spec(args.spec)
    cloud = read_cloud(args.cloud)
    t0 = time.perf_counter()
    result = compute_field(cloud, spec, name=Path(args.cloud).name)
    elapsed = time.perf_counter() - t0
    write_result(result, out)
    seg = result.segmentation
    counts = ", ".join(
        f"{seg.name_of(r)} {int((seg.region == r).sum())}" for r in range(seg.count + 1)
    )
    print(
        f"{out}: {len(result.cloud)} points (h = {result.surface.spacing:.4g}), "
        f"{spec.field} field, regions: {counts}; computed in {elapsed:.2f} s"
    )
    if result.behaviour is not None and result.behaviour.unconstrained.any():
        print(
            f"warning: {int(result.behaviour.unconstrained.sum())} points lie in components "
            f"no region touches; they hold the fallback value {result.behaviour.fallback:g}",
            file=sys.stderr,
        )
    if result.guidance is not None and result.guidance.unreached.any():
        print(
            f"warning: {int(result.guidance.unreached.sum())} free points cannot reach a target "
            "along the surface; their flow is zero",
            file=sys.stderr,
        )
    return 0


def _cmd_bench(args: argparse.Namespace) -> int:
    from .bench import run_bench

    sizes = tuple(int(s) for s in args.sizes)
    if any(s < 100 for s in sizes):
        raise UsageError("--sizes: each size must be at least 100 points")
    report = run_bench(
        sizes=sizes,
        repeats=args.repeats,
        progress=lambda line: print(line, file=sys.stderr, flush=True),
    )
    text = report.to_markdown()
    print(text)
    if args.out:
        Path(args.out).write_text(text + "\n")
    return 0


def _cmd_demo(args: argparse.Namespace) -> int:
    from .demo import run_field_demo

    return run_field_demo(Path(args.out), quick=args.quick)


def build_parser() -> argparse.ArgumentParser:
    p = _Parser(prog="teleop-vf", description="Diffusion-based virtual fixtures on surfaces.")
    sub = p.add_subparsers(dest="command", required=True, parser_class=_Parser)

    f = sub.add_parser("field", help="diffuse a spec's behaviours over a cloud")
    f.add_argument("cloud", help="point cloud: .ply, .pcd, .xyz or .npz")
    f.add_argument("--spec", required=True, help="field specification (YAML)")
    f.add_argument("--out", required=True, help="output: .npz or .ply")
    f.set_defaults(run=_cmd_field)

    b = sub.add_parser("bench", help="time the field pipeline against the reference stack")
    b.add_argument("--sizes", nargs="+", default=["10000", "30000", "100000"])
    b.add_argument("--repeats", type=int, default=3)
    b.add_argument("--out", help="also write the markdown report here")
    b.set_defaults(run=_cmd_bench)

    d = sub.add_parser("demo", help="run the paper's experiments and write a report")
    d.add_argument("--out", default="out/demo", help="report folder (default out/demo)")
    d.add_argument("--quick", action="store_true", help="fewer starts, shorter runs")
    d.add_argument("--no-meshcat", action="store_true", help="no Meshcat server or recording")
    d.set_defaults(run=_cmd_demo)
    return p


def main(argv: Sequence[str] | None = None) -> int:
    """Entry point of the ``teleop-vf`` console script."""
    try:
        args = build_parser().parse_args(argv)
        return int(args.run(args) or 0)
    except UsageError as e:
        print(f"error: {e}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print("interrupted", file=sys.stderr)
        return 130
    except _input_errors() as e:
        print(f"error: {e}", file=sys.stderr)
        return 2
