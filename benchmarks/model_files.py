"""Model files across a change: byte-identical for the same data and seed, and an old file
solves to the same pressures.

    python benchmarks/model_files.py OLD_TREE DATASET [KIND_ARGS ...]

OLD_TREE is a source tree with the previous ``scp/`` (e.g. ``git worktree add /tmp/old main``
or ``git archive main | tar -x -C /tmp/old``); this checkout is the new one. For each
identify command line (default: ``--kind affine``, ``--basis auto``, ``--basis quadratic
--threshold 50``, ``--kind auto``) both trees write a model from DATASET; the files must be
equal but for the timing fields (``created``, ``seconds``). Then the old tree's file is
solved by both trees for configs/targets/demo.csv: the pressures must agree to 1e-6 kPa.
Prints one line per case and exits 1 on a difference.
"""

from __future__ import annotations

import json
import os
import re
import subprocess
import sys
import tempfile
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
CASES = [["--kind", "affine"], ["--basis", "auto"], ["--basis", "quadratic", "--threshold",
                                                      "50"], ["--kind", "auto"]]
TIMING = re.compile(r"^\s*(created|seconds):.*$|seconds: [0-9.]+", re.M)


def scp(tree: Path, *args: str) -> subprocess.CompletedProcess:
    env = {**os.environ, "PYTHONPATH": str(tree)}
    return subprocess.run([sys.executable, "-m", "scp.cli", *args], env=env,
                          capture_output=True, text=True, check=False)


def pressures(tree: Path, model: Path) -> list[list[float]]:
    r = scp(tree, "solve", "--model", str(model), "--targets",
            str(ROOT / "configs/targets/demo.csv"), "--json")
    assert r.returncode == 0, r.stderr
    return [list(s["pressures"].values()) for s in json.loads(r.stdout)["solutions"]]


def main() -> int:
    old, dataset = Path(sys.argv[1]).resolve(), Path(sys.argv[2]).resolve()
    cases = [a.split() for a in sys.argv[3:]] or CASES
    bad = 0
    with tempfile.TemporaryDirectory() as tmp:
        for i, args in enumerate(cases):
            files = {}
            for tag, tree in (("old", old), ("new", ROOT)):
                files[tag] = Path(tmp) / f"{i}-{tag}.yaml"
                r = scp(tree, "identify", str(dataset), *args, "-o", str(files[tag]))
                assert r.returncode == 0, r.stderr
            same = (TIMING.sub("", files["old"].read_text())
                    == TIMING.sub("", files["new"].read_text()))
            p_old, p_new = pressures(old, files["old"]), pressures(ROOT, files["old"])
            dp = max(abs(a - b) for ra, rb in zip(p_old, p_new, strict=True)
                     for a, b in zip(ra, rb, strict=True))
            ok = same and dp <= 1e-6
            bad += not ok
            print(f"{' '.join(args):40s} file {'identical' if same else 'DIFFERS'}; "
                  f"old file solved by both: max |dp| {dp:.1e} kPa")
    return 1 if bad else 0


if __name__ == "__main__":
    sys.exit(main())
