"""The warm-up ``./run setup`` runs (``python -m teleop_vf.warmup``): it reaches every compiled
kernel of the package with one signature each, and drops a cached kernel whose callee's source
changed. Each check runs in a fresh process, whose numba sees only what it compiles or loads."""

from __future__ import annotations

import json
import subprocess
import sys
import textwrap
from pathlib import Path

from teleop_vf import warmup

ROOT = Path(__file__).resolve().parents[1]


def _python(script: str, cwd: Path | None = None, timeout: float = 600) -> str:
    run = subprocess.run(
        [sys.executable, "-c", textwrap.dedent(script)],
        capture_output=True,
        text=True,
        cwd=cwd,
        timeout=timeout,
    )
    assert run.returncode == 0, run.stderr
    return run.stdout


def test_the_warm_up_reaches_every_kernel_with_one_signature():
    """Every numba kernel of every module of the package (the Drake layers included, so a kernel
    put there is found too) is compiled or loaded by the warm-up's code paths, or called from
    one that is; each kernel the code calls from Python gets exactly one signature, or the
    number ``warmup.SIGNATURES`` gives it (numba
    compiles a kernel again for each new argument type, read-only arrays included)."""
    out = _python(
        """
        import json
        from teleop_vf import warmup

        found = warmup.kernels(
            warmup.import_modules(("teleop_vf", "teleop_vf.systems", "teleop_vf.diagrams"))
        )
        warmup.run_code_paths()
        called = set().union(*(warmup.callees(k) for k in found.values()))
        entry = {name: k for name, k in found.items() if k not in called}
        print(json.dumps({
            "count": len(found),
            "unreached": warmup.unreached(found),
            "signatures": {name: [str(s) for s in k.signatures] for name, k in entry.items()},
        }))
        """
    )
    result = json.loads(out.splitlines()[-1])
    assert result["count"] >= 30, result
    assert result["unreached"] == [], f"kernels the warm-up does not reach: {result['unreached']}"
    several = {
        name: sigs
        for name, sigs in result["signatures"].items()
        if len(sigs) != warmup.SIGNATURES.get(name, 1)
    }
    assert not several, f"kernels with other than one signature after the warm-up: {several}"


def test_a_changed_callee_drops_its_callers_cache(tmp_path):
    """numba's cache checks a kernel against its own module only: the warm-up's record of the
    sources behind each kernel drops the cache of one whose callee (another module) changed."""
    pkg = tmp_path / "kpkg"
    pkg.mkdir()
    (pkg / "__init__.py").write_text("")
    (pkg / "helper.py").write_text(
        "import numba\n\n\n@numba.njit(cache=True)\ndef twice(x):\n    return 2 * x\n"
    )
    (pkg / "caller.py").write_text(
        "import numba\n\nfrom kpkg.helper import twice\n\n\n"
        "@numba.njit(cache=True)\ndef run(x):\n    return twice(x) + 1\n"
    )
    script = f"""
        import json, sys
        from pathlib import Path
        sys.path.insert(0, {str(tmp_path)!r})
        from teleop_vf import warmup
        import kpkg.caller
        found = warmup.kernels([kpkg.caller, sys.modules["kpkg.helper"]])
        record = Path({str(tmp_path / "record.tsv")!r})
        dropped = warmup.drop_stale(found, warmup._read_record(record))
        value = kpkg.caller.run(3)
        warmup._write_record(record, found)
        print(json.dumps({{"dropped": dropped, "value": value,
                          "names": sorted(found), "callees": sorted(
                              warmup._name(k) for k in warmup.callees(found["kpkg.caller.run"]))}}))
        """
    first = json.loads(_python(script).splitlines()[-1])
    assert first["dropped"] == [] and first["value"] == 7
    assert first["callees"] == ["kpkg.helper.twice"]
    again = json.loads(_python(script).splitlines()[-1])
    assert again["dropped"] == [] and again["value"] == 7  # nothing changed: cache kept
    (pkg / "helper.py").write_text(
        "import numba\n\n\n@numba.njit(cache=True)\ndef twice(x):\n    return 3 * x\n"
    )
    changed = json.loads(_python(script).splitlines()[-1])
    assert changed["dropped"] == ["kpkg.caller.run", "kpkg.helper.twice"]
    assert changed["value"] == 10  # without the drop, numba would load run's stale 2 * x + 1


def test_a_kernel_called_only_by_cached_kernels_is_compiled_again(tmp_path):
    """A kernel only ever called from other kernels is compiled (and cached) with its callers:
    with its cache gone and theirs kept, running the code loads them and leaves it missing.
    The warm-up then compiles those callers afresh, which caches it again."""
    pkg = tmp_path / "kpkg"
    pkg.mkdir()
    (pkg / "__init__.py").write_text("")
    (pkg / "kernels.py").write_text(
        "import numba\n\n\n@numba.njit(cache=True)\ndef twice(x):\n    return 2 * x\n\n\n"
        "@numba.njit(cache=True)\ndef run(x):\n    return twice(x) + 1\n"
    )
    script = f"""
        import json, sys
        sys.path.insert(0, {str(tmp_path)!r})
        from teleop_vf import warmup
        import kpkg.kernels
        found = warmup.kernels([kpkg.kernels])
        value = kpkg.kernels.run(3)
        before = sorted(n for n, k in found.items() if not warmup._cached(k))
        again = warmup._recompile_callers_of_uncached(found)
        after = sorted(n for n, k in found.items() if not warmup._cached(k))
        print(json.dumps({{"value": value, "before": before, "again": again, "after": after}}))
        """
    first = json.loads(_python(script).splitlines()[-1])
    assert first == {"value": 7, "before": [], "again": [], "after": []}
    for stale in (pkg / "__pycache__").glob("kernels.twice-*"):
        stale.unlink()
    second = json.loads(_python(script).splitlines()[-1])
    assert second["value"] == 7
    assert second["before"] == ["kpkg.kernels.twice"]  # run loaded from its cache: twice not
    assert second["again"] == ["kpkg.kernels.run"] and second["after"] == []
