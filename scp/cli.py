"""The ``scp`` command line: a thin layer that parses, calls the core, and writes.

Sub-commands live in ``scp/commands/<name>.py`` and are imported only when run, so
``scp --help`` and ``scp solve`` never import scipy, pandas, control or matplotlib.
Errors are one line on stderr: exit 1 for a run-time fault, 2 for bad usage or input,
3 for an unreachable target under ``--strict``. ``--debug`` (or SCP_DEBUG=1) shows the
traceback.
"""

from __future__ import annotations

import importlib
import os
import sys
import warnings
from typing import Any

import click

from scp import __version__
from scp.errors import ScpError, ScpWarning

#: command name -> (module, one-line help shown by ``scp --help``)
COMMANDS: dict[str, tuple[str, str]] = {
    "calibrate": ("scp.commands.calibrate", "Record the zero reference of a vented rig."),
    "plan": ("scp.commands.plan", "Write a sweep plan: space-filling, uncertain, or for targets."),
    "sweep": ("scp.commands.sweep", "Acquire quasi-static equilibria over a pressure plan."),
    "identify": ("scp.commands.identify", "Fit the pressure-to-position model to a dataset."),
    "solve": ("scp.commands.solve", "Solve for the pressures that put the tip at targets."),
    "workspace": ("scp.commands.workspace", "Sample what the arm can reach, from a model."),
    "validate": ("scp.commands.validate", "Command solved pressures and measure the error."),
    "reach": ("scp.commands.reach", "Reach targets by closed-loop correction from the tracker."),
    "import-csv": ("scp.commands.import_csv", "Convert a CSV of equilibria to an scp dataset."),
    "serve": ("scp.commands.serve", "Serve the simulated rig over the UDP protocol."),
    "describe": ("scp.commands.describe", "Describe any scp artefact."),
}


class LazyGroup(click.Group):
    def list_commands(self, ctx: click.Context) -> list[str]:
        return [name for name, (mod, _) in COMMANDS.items() if _module_exists(mod)]

    def get_command(self, ctx: click.Context, name: str) -> click.Command | None:
        if name not in COMMANDS or not _module_exists(COMMANDS[name][0]):
            return None
        module = importlib.import_module(COMMANDS[name][0])
        return _guard_outputs(module.command, getattr(module, "OUTPUTS", {"output": None}))

    def format_commands(self, ctx: click.Context, formatter: click.HelpFormatter) -> None:
        rows = [(n, COMMANDS[n][1]) for n in self.list_commands(ctx)]
        if rows:
            with formatter.section("Commands"):
                formatter.write_dl(rows)


def _guard_outputs(cmd: click.Command, outputs: dict[str, str | None]) -> click.Command:
    """One mechanism for every command that writes: before the command runs, its outputs
    (the parameters named in the module's ``OUTPUTS``, kind or None; default ``output``)
    are checked against every file parameter it reads (no output may be one of its inputs)
    and against what already exists there (another kind of file is replaced only with
    ``--force``); the inputs stay protected for every later write of the command
    (scp.artefacts.check_output)."""
    if getattr(cmd, "_scp_guarded", False) or not any(p.name in outputs for p in cmd.params):
        return cmd
    from scp import artefacts
    from scp.commands import extension_problem

    cmd.params.append(click.Option(
        ["--force"], is_flag=True, expose_value=False, is_eager=True,
        callback=lambda ctx, param, value: artefacts.set_force(value),
        help="Replace an existing output file of another kind (never one of the inputs)."))
    callback = cmd.callback
    files = [p.name for p in cmd.params if isinstance(p.type, click.Path) and p.name]

    def guarded(**kwargs: object) -> object:
        force = artefacts._POLICY["force"]
        inputs = {}
        for n in files:   # a repeatable or variadic file parameter: every one of its files
            values = kwargs.get(n)
            values = values if isinstance(values, tuple) else (values,)
            for k, v in enumerate(values):
                if n not in outputs and isinstance(v, (str, os.PathLike)):
                    role = n.removesuffix("_path").replace("_", " ")
                    inputs[role if k == 0 else f"{role} {k + 1}"] = v
        artefacts.reset_write_policy(inputs, force)
        outs = {n: kwargs[n] for n in outputs if isinstance(kwargs.get(n), (str, os.PathLike))}
        params = {p.name: p for p in cmd.params}
        for n, path in outs.items():
            artefacts.check_output(path, None)       # never over an input: said first
            problem = extension_problem(params[n].type, path) if n in params else None
            if problem:
                raise click.BadParameter(problem, param=params[n])
            artefacts.check_output(path, outputs[n])
            for m, other in outs.items():
                if m < n and os.path.abspath(other) == os.path.abspath(path):
                    raise click.UsageError(f"--{n} and --{m} are the same file ({path})")
        for p in cmd.params:   # an output_path option not in OUTPUTS: its extension still
            if p.name not in outs and isinstance(kwargs.get(p.name or ""), str):
                problem = extension_problem(p.type, kwargs[p.name or ""])
                if problem:
                    raise click.BadParameter(problem, param=p)
        try:
            return callback(**kwargs) if callback is not None else None
        finally:  # the policy is the running command's only (scp.cli.main may run again)
            artefacts.reset_write_policy()

    cmd.callback = guarded
    cmd._scp_guarded = True  # type: ignore[attr-defined]
    return cmd


def _module_exists(module: str) -> bool:
    rel = module.split(".", 1)[1].replace(".", os.sep) + ".py"
    return os.path.exists(os.path.join(os.path.dirname(__file__), rel))


@click.group(cls=LazyGroup, context_settings={"help_option_names": ["-h", "--help"]})
@click.version_option(__version__, prog_name="scp")
@click.option("--debug", is_flag=True, envvar="SCP_DEBUG", help="Show tracebacks on errors.")
@click.pass_context
def cli(ctx: click.Context, debug: bool) -> None:
    """scp: quasi-static inverse control of pneumatic soft continuum manipulators.

    calibrate -> sweep -> identify -> solve -> validate, each reading and writing
    artefacts by path. Exit status: 0 ok, 1 run-time fault, 2 bad usage or input,
    3 unreachable target under --strict.
    """
    ctx.obj = {"debug": debug}


def _one_line(message: object) -> str:
    """Every error is one line: a library's multi-line message (pyarrow's run to 50 lines)
    is joined."""
    return " ".join(str(message).split())


def _debug_requested(argv: list[str]) -> bool:
    return "--debug" in argv or os.environ.get("SCP_DEBUG", "") not in ("", "0")


def _show_warning(message: Warning | str, category: type[Warning], filename: str, lineno: int,
                  file: Any = None, line: str | None = None) -> None:
    """scp's warnings (scp.errors.ScpWarning) a command did not collect itself are printed as
    its notes (``warning: ...``); any other warning as Python prints it."""
    if issubclass(category, ScpWarning):
        from rich.markup import escape

        from scp import console

        console.warn(escape(str(message)))
    else:
        _python_show_warning(message, category, filename, lineno, file, line)


_python_show_warning = warnings.showwarning


def main(argv: list[str] | None = None) -> None:
    argv = list(sys.argv[1:] if argv is None else argv)
    debug = _debug_requested(argv)
    if "scp.artefacts" in sys.modules:   # a fresh write policy per run (in-process use)
        sys.modules["scp.artefacts"].reset_write_policy()
    shown, warnings.showwarning = warnings.showwarning, _show_warning
    try:
        rc = cli.main(args=argv, prog_name="scp", standalone_mode=False)
    except ScpError as exc:
        if debug:
            raise
        click.echo(f"scp: error: {_one_line(exc)}", err=True)
        sys.exit(exc.exit_code)
    except click.exceptions.Abort:
        click.echo("scp: interrupted", err=True)
        sys.exit(130)
    except KeyboardInterrupt:
        click.echo("scp: interrupted", err=True)
        sys.exit(130)
    except click.ClickException as exc:
        exc.show()
        sys.exit(exc.exit_code)
    except click.exceptions.Exit as exc:
        sys.exit(exc.exit_code)
    except OSError as exc:  # disk full, permission denied, ...: name the file
        if debug:
            raise
        where = f"{exc.filename}: " if getattr(exc, "filename", None) else ""
        click.echo(f"scp: error: {where}{_one_line(exc.strerror or exc)}", err=True)
        sys.exit(1)
    except Exception as exc:  # a bug: one line, the traceback on request
        if debug:
            raise
        click.echo(f"scp: internal error: {type(exc).__name__}: {_one_line(exc)} "
                   "(run with --debug for the traceback)", err=True)
        sys.exit(1)
    finally:
        warnings.showwarning = shown
    sys.exit(rc if isinstance(rc, int) else 0)


if __name__ == "__main__":  # pragma: no cover
    main()
