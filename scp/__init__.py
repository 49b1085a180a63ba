"""scp: quasi-static inverse control of pneumatic soft continuum manipulators.

The pipeline's stages as library functions (the CLI, ``scp <stage>``, is a thin layer over
them)::

    import scp
    ds = scp.load_dataset("datasets/asl-trunk/dataset.parquet")
    fit = scp.identify(ds)                       # Identification (Eq. 5): .model, .metrics, ...
    sol = scp.solve(fit.model, [[30, 20, -25]])  # Solutions: .pressures (n, m), ...
    with scp.open_rig("configs/rigs/sim.yaml") as rig:
        cal = scp.calibrate(rig)
        data = scp.sweep(rig, cal, scp.load_plan("configs/sweeps/small.yaml"))

Every name is imported on first use (PEP 562), so ``import scp`` costs what ``scp --help``
does: no scipy, pandas, control or matplotlib until a stage needs them. Errors are
:class:`InputError` (a ValueError: bad input, naming the file, field or argument),
:class:`RigFault` (a run-time fault of the rig) and :class:`Unreachable`; warnings are
issued with :func:`warnings.warn` in the categories of :mod:`scp.errors`.
"""


__version__ = "0.1.0"

#: public name -> "module:attribute" (the module alone when the module is the object)
_API: dict[str, str] = {
    # the stages
    "calibrate": "scp.calibration:calibrate",
    "sweep": "scp.acquire.session:sweep",
    "identify": "scp.identify",          # callable: scp.identify.stage.identify
    "solve": "scp.solve",                # callable: scp.solve.solve
    "validate": "scp.validate",          # callable: scp.validate.validate
    "validate_dataset": "scp.validate:validate_dataset",
    "reach": "scp.reach",                # callable: scp.reach.reach (closed loop)
    # loading artefacts and opening rigs
    "open_rig": "scp.rig.config:open_rig",
    "load_rig_config": "scp.rig.config:load_rig_config",
    "load_calibration": "scp.calibration:load_calibration",
    "load_plan": "scp.acquire.plan:load_plan",
    "load_dataset": "scp.identify.dataset:load_dataset",
    "load_model": "scp.model:load_model",
    # the model kinds: kinds() lists them (built-in and plug-ins, docs/plugins.md)
    "models": "scp.models",
    # what they return
    "Calibration": "scp.calibration:Calibration",
    "Plan": "scp.acquire.plan:Plan",
    "Sweep": "scp.acquire.session:Sweep",
    "Dataset": "scp.identify.dataset:IdentificationData",
    "Identification": "scp.identify.stage:Identification",
    "Model": "scp.model:Model",
    "Solutions": "scp.solve.solutions:Solutions",
    "Validation": "scp.validate:Validation",
    "RandomTargets": "scp.targets:RandomTargets",
    "GridTargets": "scp.targets:GridTargets",
    "ReachResult": "scp.reach:ReachResult",
    # errors and warnings
    "ScpError": "scp.errors:ScpError",
    "InputError": "scp.errors:InputError",
    "RigFault": "scp.errors:RigFault",
    "SafetyError": "scp.errors:SafetyError",
    "Unreachable": "scp.errors:Unreachable",
    "ScpWarning": "scp.errors:ScpWarning",
}

__all__ = sorted(_API)


def __getattr__(name: str) -> object:  # PEP 562; nothing is imported before this runs
    import importlib

    try:
        target = _API[name]
    except KeyError:
        raise AttributeError(f"module 'scp' has no attribute {name!r}") from None
    module, _, attr = target.partition(":")
    obj = importlib.import_module(module)
    if attr:
        obj = getattr(obj, attr)
        globals()[name] = obj  # later look-ups skip __getattr__
    return obj


def __dir__() -> list[str]:
    return sorted(set(globals()) | set(__all__))
