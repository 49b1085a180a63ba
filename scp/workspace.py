"""What the arm can reach, from a model: ``scp workspace`` (issue 24 part 4).

The model's pressure box is sampled with a scrambled Sobol sequence (``scipy.stats.qmc``,
seeded) and every sample goes through the forward model (``predict``, ``predict_std``,
``extrapolating``), in blocks of :data:`BLOCK` samples: :func:`sample_block` is a pure
function of (model, seed, first index, count), so a block drawn on a Dask worker is the
block drawn here (``Sobol.fast_forward``), and the table is the same whatever the
scheduler. Per block only the table's rows and the occupied voxels are kept; the voxels
are merged as the blocks arrive, so memory is a block plus the occupied voxels, whatever
the number of samples.

What it writes (:meth:`Workspace.save`, all atomically):

* a ``scp.workspace/1`` Parquet table, one row per sample: the pressures, the tip, its
  predicted std and whether the model extrapolates there (written block by block);
* a ``scp.workspace-summary/1`` YAML: the reachable volume (occupied voxels of the given
  edge, in cm^3 for outputs in mm), the bounding box, the share of that volume whose
  voxels hold a sample inside the data region (the model's measured configurations), the
  number of samples per occupied voxel (how densely the voxels were sampled);
* a PNG of three orthogonal projections of the occupied voxels (sample density) with the
  model's prediction at its measured configurations over them (scp.report).

:func:`workspace_targets` draws random targets from such a table (``scp solve --random N
--workspace W``, ``scp validate --random N --workspace W``).
"""

from __future__ import annotations

import os
import warnings
from collections.abc import Callable, Iterator
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from scp.errors import InputError

#: samples per block (2^18: a power of two keeps every block a balanced Sobol stretch)
BLOCK = 1 << 18
#: the most samples one run takes (a 10^9-row table is ~100 GB)
MAX_SAMPLES = 1 << 31
#: voxel index offset and bits per axis in the packed voxel key
_OFF, _BITS = 1 << 20, 21


def _sobol(d: int, seed: int, start: int) -> Any:
    """The scrambled Sobol engine of ``seed`` in ``d`` dimensions, at sample ``start``."""
    from scipy.stats import qmc

    eng = qmc.Sobol(d=d, scramble=True, seed=np.random.default_rng(seed))
    if start:
        eng.fast_forward(start)
    return eng


def _draw(eng: Any, lo: np.ndarray, hi: np.ndarray, count: int) -> np.ndarray:
    """The engine's next ``count`` samples over the box [lo, hi]."""
    with warnings.catch_warnings():   # balance: only a whole 2^k run is balanced
        warnings.simplefilter("ignore", UserWarning)
        u = eng.random(count)
    return lo + u * (hi - lo)


def sobol_pressures(lo: np.ndarray, hi: np.ndarray, seed: int, start: int, count: int
                    ) -> np.ndarray:
    """Samples ``start`` .. ``start + count - 1`` of the scrambled Sobol sequence of
    ``seed`` over the box [lo, hi] (the same points however the range is cut)."""
    return _draw(_sobol(len(lo), seed, start), lo, hi, count)


def voxel_keys(tips: np.ndarray, voxel: float) -> np.ndarray:
    """One int64 per tip: its voxel (edge ``voxel``, the grid anchored at 0) packed."""
    idx = np.floor(tips[:, :3] / voxel).astype(np.int64)
    if idx.size and (idx.min() < -_OFF or idx.max() >= _OFF):
        raise InputError(f"voxel {voxel:g}: too small for a workspace this large (more than "
                         f"{_OFF} voxels from the origin)", argument="voxel")
    idx += _OFF
    return (idx[:, 0] << (2 * _BITS)) | (idx[:, 1] << _BITS) | idx[:, 2]


def unpack_keys(keys: np.ndarray) -> np.ndarray:
    """The (k, 3) voxel indices of packed keys."""
    mask = (1 << _BITS) - 1
    return np.column_stack([(keys >> (2 * _BITS)) & mask, (keys >> _BITS) & mask,
                            keys & mask]) - _OFF


#: rows per evaluation inside a block: the forward model's temporaries stay a few MB (in
#: cache, and reused by malloc instead of faulted in afresh for every block)
CHUNK = 1 << 14


@dataclass
class Block:
    """One block of samples: the table's columns, its occupied voxels (sorted packed keys),
    the samples in each and how many of them lie inside the data region, and the tips' box."""

    columns: dict[str, np.ndarray]
    keys: np.ndarray
    counts: np.ndarray
    inside_counts: np.ndarray
    lo: np.ndarray
    hi: np.ndarray


def _forward(model: Any, P: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(tips, predicted std, extrapolating) of the pressures P, :data:`CHUNK` rows at a
    time (row by row the same values: the models evaluate every row alone). The tips and
    std are column-major: each column is the table's, contiguous."""
    n, m = len(P), len(model.outputs)
    tips, std = np.empty((n, m), order="F"), np.empty((n, m), order="F")
    extrap = np.empty(n, dtype=bool)
    for s in range(0, n, CHUNK):
        p = P[s:s + CHUNK]
        tips[s:s + CHUNK] = model.predict(p)
        std[s:s + CHUNK] = model.predict_std(p)
        extrap[s:s + CHUNK] = model.extrapolating(p)[0]
    return tips, std, extrap


def count_voxels(tips: np.ndarray, voxel: float, inside: np.ndarray
                 ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(keys, counts, inside counts) of the voxels the tips occupy: the sorted packed keys
    (:func:`voxel_keys`), the tips in each, and those of them flagged in ``inside``. One
    ``bincount`` over the tips' bounding box of voxels when it is small (the usual case:
    a block's tips fill most of it), else a sort (``np.unique``)."""
    idx = np.floor(tips[:, :3] / voxel).astype(np.int64)
    lo, hi = idx.min(axis=0), idx.max(axis=0)
    if lo.min() < -_OFF or hi.max() >= _OFF:
        raise InputError(f"voxel {voxel:g}: too small for a workspace this large (more than "
                         f"{_OFF} voxels from the origin)", argument="voxel")
    shape = hi - lo + 1
    cells = int(np.prod(shape))
    if cells <= max(8 * len(idx), 1 << 20):
        idx -= lo
        lin = (idx[:, 0] * shape[1] + idx[:, 1]) * shape[2] + idx[:, 2]
        counts = np.bincount(lin, minlength=cells)
        occupied = np.flatnonzero(counts)
        inside_counts = np.bincount(lin[inside], minlength=cells)[occupied]
        cell = np.column_stack(np.unravel_index(occupied, tuple(shape))) + lo + _OFF
        keys = (cell[:, 0] << (2 * _BITS)) | (cell[:, 1] << _BITS) | cell[:, 2]
        return keys, counts[occupied], inside_counts
    keys, inverse, counts = np.unique(voxel_keys(tips, voxel), return_inverse=True,
                                      return_counts=True)
    return keys, counts, np.bincount(inverse[inside], minlength=len(keys))


def evaluate_block(model: Any, P: np.ndarray, voxel: float) -> Block:
    """The block of the pressures P (k, n): the table's columns and the occupied voxels."""
    tips, std, extrap = _forward(model, P)
    cols: dict[str, np.ndarray] = {ch.column: np.ascontiguousarray(P[:, j])
                                   for j, ch in enumerate(model.inputs)}
    cols |= {ch.column: tips[:, j] for j, ch in enumerate(model.outputs)}
    cols |= {f"predicted_std_{ch.column}": std[:, j] for j, ch in enumerate(model.outputs)}
    cols["extrapolating"] = extrap
    keys, counts, inside_counts = count_voxels(tips, voxel, ~extrap)
    return Block(cols, keys, counts, inside_counts,
                 tips[:, :3].min(axis=0), tips[:, :3].max(axis=0))


def sample_block(model: Any, seed: int, start: int, count: int, voxel: float) -> Block:
    """Samples ``start`` .. ``start + count - 1`` through the model: a pure function (the
    unit of work of a Dask worker)."""
    return evaluate_block(model, sobol_pressures(model.p_min, model.p_max, seed, start, count),
                          voxel)


def merge_voxels(keys: list[np.ndarray], *counts: list[np.ndarray]
                 ) -> tuple[np.ndarray, ...]:
    """Sorted keys and summed counts of several (keys, counts, ...) voxel lists."""
    k = np.concatenate(keys)
    order = np.argsort(k, kind="stable")
    k = k[order]
    first = np.flatnonzero(np.r_[True, k[1:] != k[:-1]]) if len(k) else np.empty(0, np.intp)
    return (k[first], *(np.add.reduceat(np.concatenate(c)[order], first) if len(k)
                        else np.empty(0, np.int64) for c in counts))


class Occupancy:
    """The occupied voxels merged over blocks: keys (sorted), sample counts, and the keys
    of voxels with a sample inside the data region. Blocks are merged lazily, when the
    pending ones outgrow the merged set (each merge one sort), so adding is cheap."""

    def __init__(self, voxel: float) -> None:
        self.voxel = voxel
        self._keys = np.empty(0, np.int64)
        self._counts = np.empty(0, np.int64)
        self._inside = np.empty(0, np.int64)
        self._pending: list[Block] = []
        self._pending_rows = 0
        self.lo: np.ndarray | None = None
        self.hi: np.ndarray | None = None

    def add(self, b: Block) -> None:
        self._pending.append(Block({}, b.keys, b.counts, b.inside_counts, b.lo, b.hi))
        self._pending_rows += len(b.keys)
        self.lo = b.lo if self.lo is None else np.minimum(self.lo, b.lo)
        self.hi = b.hi if self.hi is None else np.maximum(self.hi, b.hi)
        if self._pending_rows > max(4 * len(self._keys), 1 << 21):
            self._merge()

    def _merge(self) -> None:
        if self._pending:
            parts = self._pending
            self._keys, self._counts, self._inside = merge_voxels(
                [self._keys, *(b.keys for b in parts)],
                [self._counts, *(b.counts for b in parts)],
                [self._inside, *(b.inside_counts for b in parts)])
            self._pending, self._pending_rows = [], 0

    @property
    def keys(self) -> np.ndarray:
        self._merge()
        return self._keys

    @property
    def counts(self) -> np.ndarray:
        self._merge()
        return self._counts

    @property
    def inside(self) -> np.ndarray:
        """The keys of the voxels holding a sample inside the data region."""
        self._merge()
        return self._keys[self._inside > 0]

    def projection(self, a: int, b: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """The samples per (a, b) voxel column: (image (na, nb), edges a, edges b)."""
        idx = unpack_keys(self.keys)
        ia, ib = idx[:, a] - idx[:, a].min(), idx[:, b] - idx[:, b].min()
        shape = (int(ia.max()) + 1, int(ib.max()) + 1)
        img = np.bincount(ia * shape[1] + ib, weights=self.counts,
                          minlength=shape[0] * shape[1]).reshape(shape)
        ea = (np.arange(img.shape[0] + 1) + idx[:, a].min()) * self.voxel
        eb = (np.arange(img.shape[1] + 1) + idx[:, b].min()) * self.voxel
        return img, ea, eb


def _blocks(n: int) -> list[tuple[int, int]]:
    return [(s, min(BLOCK, n - s)) for s in range(0, n, BLOCK)]


def _serial(model: Any, seed: int, n: int, voxel: float) -> Iterator[Block]:
    """The blocks of :func:`sample_block`, drawn from one engine in turn (fast-forwarding
    a fresh one to each block's start costs as much as the block's samples)."""
    eng = _sobol(len(model.inputs), seed, 0)
    lo, hi = model.p_min, model.p_max
    for _, count in _blocks(n):
        yield evaluate_block(model, _draw(eng, lo, hi, count), voxel)


def _distributed(client: Any, model: Any, seed: int, n: int, voxel: float) -> Iterator[Block]:
    """The blocks on the cluster, in order (scp.solve.stream.in_order)."""
    from scp.solve.stream import in_order, limited_blas

    [model_f] = client.scatter([model], broadcast=True)
    return in_order(client, limited_blas(sample_block),
                    ((model_f, seed, start, count, voxel) for start, count in _blocks(n)))


@dataclass
class Workspace:
    """What :func:`workspace` returns: the summary and what the picture needs (the table
    was written while sampling)."""

    summary: dict[str, Any]
    occupancy: Occupancy
    measured: np.ndarray | None     # the model's prediction at its measured configurations
    model_label: str
    made_from: dict[str, Any]
    output_names: list[str]
    unit: str

    def save(self, summary: str | os.PathLike, png: str | os.PathLike | None = None) -> None:
        """Write the ``scp.workspace-summary/1`` YAML and the projections' PNG."""
        from scp.artefacts import write_yaml

        if png is not None:
            from scp.report import workspace_png

            workspace_png(png, self)
            self.summary["report_png"] = str(png)
        write_yaml(summary, "workspace-summary", {"summary": self.summary},
                   inputs=self.made_from)


def _check(model: Any, samples: int, voxel: float) -> str:
    names = [ch.name for ch in model.outputs]
    if names[:3] != ["x", "y", "z"]:
        raise InputError("workspace needs a model whose first outputs are x, y, z",
                         argument="model")
    units = {ch.unit for ch in model.outputs[:3]}
    if len(units) != 1:
        raise InputError(f"workspace: x, y, z in different units ({', '.join(sorted(units))})",
                         argument="model")
    if not 1 <= samples <= MAX_SAMPLES:
        raise InputError(f"samples {samples}: must be 1 to {MAX_SAMPLES}", argument="samples")
    if not (np.isfinite(voxel) and voxel > 0):
        raise InputError(f"voxel {voxel:g}: must be a positive length", argument="voxel")
    return units.pop() or ""


def _measured_tips(model: Any) -> np.ndarray | None:
    region = getattr(model, "region", None)
    if region is None:
        return None
    return model.predict(region.box_min + region.points * region.span)


def workspace(model: Any, samples: int, output: str | os.PathLike, *, seed: int = 0,
              voxel: float = 5.0, scheduler: str | None = None,
              made_from: dict[str, Any] | None = None,
              progress: Callable[[int, int, str], None] | None = None) -> Workspace:
    """Sample ``samples`` pressures of the model's box (scrambled Sobol, ``seed``) through
    the forward model, write the ``scp.workspace/1`` table to ``output`` block by block
    and return the voxel summary (``voxel``: the edge in the outputs' unit). ``scheduler``:
    the blocks on Dask (scp.solve.stream.open_scheduler)."""
    import contextlib

    from scp.artefacts import parquet_stream

    unit = _check(model, int(samples), float(voxel))
    made_from = dict(made_from or {})
    occ = Occupancy(float(voxel))
    meta = {"samples": int(samples), "seed": int(seed), "sequence": "scrambled Sobol "
            "(scipy.stats.qmc.Sobol, seeded)", "voxel": float(voxel),
            "inputs": [ch.to_doc(True) for ch in model.inputs],
            "outputs": [ch.to_doc(False) for ch in model.outputs]}
    done = 0
    with contextlib.ExitStack() as stack:
        write = stack.enter_context(parquet_stream(output, "workspace", inputs=made_from,
                                                   meta=meta))
        if scheduler is not None:
            from scp.solve.stream import open_scheduler

            client = stack.enter_context(open_scheduler(scheduler))
            blocks = _distributed(client, model, int(seed), int(samples), float(voxel))
        else:
            blocks = _serial(model, int(seed), int(samples), float(voxel))
        if progress is not None:
            progress(0, int(samples), "")
        for b in blocks:
            write(b.columns)
            occ.add(b)
            done += len(b.columns["extrapolating"])
            if progress is not None:
                progress(done, int(samples), "")
    v3 = occ.voxel ** 3
    volume = len(occ.keys) * v3
    summary: dict[str, Any] = {
        "samples": int(samples), "seed": int(seed), "voxel": occ.voxel, "unit": unit,
        "occupied_voxels": int(len(occ.keys)),
        "volume": float(volume),
        "volume_cm3": float(volume / 1000.0) if unit == "mm" else None,
        "samples_per_voxel": {"mean": float(occ.counts.mean()),
                              "min": int(occ.counts.min())},
        "bounding_box": {ch.name: [float(occ.lo[j]), float(occ.hi[j])]
                         for j, ch in enumerate(model.outputs[:3])},
        "inside_data_region": (float(len(occ.inside) / len(occ.keys))
                               if model.region is not None else None),
        "table": str(output),
    }
    return Workspace(summary, occ, _measured_tips(model), getattr(model, "label", "") or "",
                     made_from, [ch.name for ch in model.outputs[:3]], unit)


def workspace_targets(path: str | os.PathLike, model: Any, n: int, seed: int = 0
                      ) -> np.ndarray:
    """``n`` rows of a ``scp.workspace/1`` table drawn at random (without replacement,
    seeded), as targets for ``model`` (its outputs' columns): reachable by construction.
    Read in record batches: memory of ``n`` targets, whatever the table's size."""
    import pyarrow.parquet as pq

    from scp.artefacts import check_schema, read_parquet_meta

    path = Path(path)
    meta = read_parquet_meta(path, "scp.workspace/1")
    check_schema(path, meta.get("schema"), "workspace")
    pf = pq.ParquetFile(path, pre_buffer=False, buffer_size=1 << 20)
    cols = [ch.column for ch in model.outputs]
    missing = [c for c in cols if c not in pf.schema_arrow.names]
    if missing:
        raise InputError(f"{path}: column '{missing[0]}' is missing (the workspace of another "
                         "model?)")
    rows = pf.metadata.num_rows
    if n > rows:
        raise InputError(f"random {n}: the workspace {path} has only {rows} samples",
                         argument="random")
    draw = np.random.default_rng(seed).choice(rows, size=n, replace=False)
    order = np.argsort(draw)
    wanted = draw[order]
    got = np.empty((n, len(cols)))
    start, k = 0, 0
    for batch in pf.iter_batches(batch_size=BLOCK, columns=cols):
        stop = start + batch.num_rows
        j = np.searchsorted(wanted, stop)
        if j > k:
            block = np.column_stack([batch.column(i).to_numpy(zero_copy_only=False)
                                     for i in range(len(cols))])
            got[k:j] = block[wanted[k:j] - start]
            k = j
        start = stop
    T = np.empty_like(got)
    T[order] = got
    return T
