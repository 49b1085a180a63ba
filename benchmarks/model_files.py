"""Model files across a change: byte-identical for the same data and seed, and an old file
solves to the same pressures.

    python benchmarks/model_files.py [OLD_TREE [DATASET [KIND_ARGS ...]]]

OLD_TREE is a source tree with the previous ``scp/`` (e.g. ``git worktree add /tmp/old main``
or ``git archive main | tar -x -C /tmp/old``); this checkout is the new one. Without it (as
``make bench`` runs it) the old tree is ``git archive`` of ``main`` (``origin/main``, else
``HEAD``, when there is no ``main``) in a temporary folder. Without DATASET it is made on the
simulator by the new tree: ``scp calibrate`` and ``scp sweep`` of a 60-configuration Latin
hypercube (:data:`PLAN`, seed 1; about 10 s). For each identify command line (default:
``--kind affine``, ``--basis auto``, ``--basis quadratic --threshold 50``, ``--kind auto``)
both trees write a model from DATASET; the files must be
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
#: the default DATASET's plan: enough configurations for every default case (basis and gp
#: kinds cross-validate on 5 folds), a few seconds of simulator time
PLAN = """schema: scp.plan/1
name: model-files
seed: 0
design: {kind: lhs, n: 60, round_kpa: 5}
repeats: 1
"""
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


def old_tree(tmp: Path) -> Path:
    """``git archive`` of main (origin/main, HEAD) under ``tmp``: the default old tree."""
    def git(*args: str, **kw: object) -> subprocess.CompletedProcess:
        return subprocess.run(["git", "-C", str(ROOT), *args], check=False, **kw)

    ref = next(r for r in ("main", "origin/main", "HEAD")
               if git("rev-parse", "--verify", "--quiet", r,
                      capture_output=True).returncode == 0)
    out = tmp / "old"
    out.mkdir()
    archive = git("archive", ref, "scp", capture_output=True)
    assert archive.returncode == 0, archive.stderr
    subprocess.run(["tar", "-x", "-C", str(out)], input=archive.stdout, check=True)
    print(f"old tree: git archive {ref} ({out})")
    return out


def sim_dataset(tmp: Path) -> Path:
    """The default DATASET: :data:`PLAN` swept on the simulator (seed 1) by this tree."""
    rig, cal, plan = ROOT / "configs/rigs/sim.yaml", tmp / "cal.yaml", tmp / "plan.yaml"
    out = tmp / "dataset.parquet"
    plan.write_text(PLAN)
    for args in (["calibrate", "--rig", str(rig), "--seed", "1", "--duration", "1",
                  "--settle", "0", "-o", str(cal)],
                 ["sweep", "--rig", str(rig), "--calibration", str(cal), "--plan", str(plan),
                  "--seed", "1", "-o", str(out)]):
        r = scp(ROOT, *args)
        assert r.returncode == 0, r.stderr
    print(f"dataset: {out} (the simulator, {PLAN.split(chr(10))[3]})")
    return out


def main(argv: list[str]) -> int:
    if argv[:1] in (["-h"], ["--help"]):
        print(__doc__)
        return 0
    bad = 0
    with tempfile.TemporaryDirectory() as tmp:
        old = Path(argv[0]).resolve() if argv else old_tree(Path(tmp))
        dataset = Path(argv[1]).resolve() if len(argv) > 1 else sim_dataset(Path(tmp))
        cases = [a.split() for a in argv[2:]] or CASES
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
    sys.exit(main(sys.argv[1:]))
