"""``scp serve``: serve the simulated rig behind the UDP protocol (docs/wire-format.md).

Stands for a lab's tracker relay and pressure gateway: streams the simulator's tracker
frames as pose lines and accepts pressure command lines (acknowledging each, refusing any
outside the served rig's limits), in real time or faster. Point a ``kind: udp`` rig config
(configs/rigs/udp-loopback.yaml) at it and every command runs over real sockets.

    scp serve --rig configs/rigs/sim.yaml --listen 127.0.0.1:9870 --send-to 127.0.0.1:9871

The server serves one client: the ``--send-to`` address, or else the first that says
``hello`` (a udp rig does when it opens) or sends a valid command; with ``--session ID`` only
a client whose rig config has ``udp.session: ID``. Any other sender is answered ``nak``,
counted and ignored, so ``scp calibrate`` against a server started for someone else is
refused; a client's ``bye`` (on closing) frees the server for the next one.
Fault-injection options exist for tests.
"""

from __future__ import annotations

from collections.abc import Callable
from pathlib import Path
from typing import Any

import click

from scp import console
from scp.commands import epilog, flags, rig_option
from scp.errors import InputError, RigFault
from scp.rig.config import load_rig_config, open_rig
from scp.rig.guard import Terminated
from scp.rig.serve import Faults, RigServer, parse_speed
from scp.rig.udp import UdpSettings, format_address, parse_address
from scp.rig.wire import CommandFormat, PoseFormat, is_session_id


@click.command("serve", epilog=epilog(
    "scp serve --rig configs/rigs/sim.yaml --listen 127.0.0.1:9870 \\",
    "    --send-to 127.0.0.1:9871 --speed 10 &",
    "scp calibrate --rig configs/rigs/udp-loopback.yaml -o cal.yaml   # talks to it"))
@rig_option()
@click.option("--listen", default="127.0.0.1:9870", show_default=True,
              help="host:port for commands in (and the source of poses); port 0 = any free.")
@click.option("--send-to", default=None,
              help="host:port of the one client: poses go there, only its commands are "
                   "obeyed [default: the first client].")
@click.option("--session", default=None,
              help="Serve only a client whose hello names this session (its rig config's "
                   "udp.session).")
@click.option("--speed", default="1.0", show_default=True,
              help="Rig seconds per wall second, or 'fast' (about "
                   "8000 pose lines/s, or as fast as the simulator computes).")
@click.option("--duration", default=None, type=float,
              help="Stop after this many rig seconds [default: run until interrupted].")
@click.option("--seed", default=None, type=int, help="Seed of the simulated rig.")
@click.option("--wire", "wire_path", default=None,
              type=click.Path(dir_okay=False, path_type=Path),
              help="A udp rig config whose pose/command formats to speak "
                   "[default: the formats of configs/rigs/udp-loopback.yaml].")
@click.option("--loss", default=0.0, show_default=True, type=float,
              help="Fault: fraction of pose datagrams dropped.")
@click.option("--reorder", default=0.0, show_default=True, type=float,
              help="Fault: fraction of pose datagrams sent late (after the next).")
@click.option("--garbage", default=0.0, show_default=True, type=float,
              help="Fault: garbage datagrams per pose datagram.")
@click.option("--stall-after", default=None, type=float,
              help="Fault: stop streaming poses after this many rig seconds.")
@click.option("--other-port", is_flag=True,
              help="Fault: send poses from a different port than --listen.")
@click.option("--intruder", default=0.0, show_default=True, type=float,
              help="Fault: fraction of frames also sent, shifted, from another port.")
@click.option("--ack-loss", default=0.0, show_default=True, type=float,
              help="Fault: fraction of acknowledgements dropped.")
@click.option("--json", "as_json", is_flag=True, help="Print a summary as JSON on stdout.")
def command(rig: str, listen: str, send_to: str | None, session: str | None, speed: str,
            duration: float | None, seed: int | None, wire_path: Path | None, loss: float,
            reorder: float, garbage: float, stall_after: float | None, other_port: bool,
            intruder: float, ack_loss: float, as_json: bool) -> None:
    """Serve the simulated rig over the UDP protocol."""
    rig_path = Path(rig)
    listen_addr, dest = _endpoints(listen, send_to)
    _check_session_duration(session, duration)
    with flags(speed="--speed", loss="--loss", reorder="--reorder", garbage="--garbage",
               stall_after_s="--stall-after", intruder="--intruder", ack_loss="--ack-loss"):
        speed_v = parse_speed(speed)
        faults = Faults(loss=loss, reorder=reorder, garbage=garbage, stall_after_s=stall_after,
                        other_port=other_port, intruder=intruder, ack_loss=ack_loss)
    cfg = load_rig_config(rig_path)
    if cfg.kind == "udp":
        raise InputError(f"{rig_path}: field 'kind' is 'udp'; scp serve serves a simulated rig")
    pose_fmt, command_fmt = _wire_formats(wire_path, cfg, rig_path)
    overrides = {"seed": seed} if seed is not None else {}
    with open_rig(cfg, **overrides) as rig:
        server = RigServer(rig, listen=listen_addr, send_to=dest, speed=speed_v,
                           pose_format=pose_fmt, command_format=command_fmt, faults=faults,
                           seed=seed, duration_s=duration, session=session)
        try:
            # plain echo (not rich): scripts wait for this exact line to learn the port, and
            # it comes once SIGINT/SIGTERM stop the server cleanly (a signal sent on reading
            # it is never the default action's)
            banner = _banner(cfg.name, server.address, dest, session, speed_v)
            if _serve_until_signalled(server, lambda: click.echo(banner, err=True)):
                console.info("scp serve: stopped; the rig was vented")
        finally:
            server.close()
    summary = server.summary()
    console.info(f"scp serve: {summary['rig_time_s']:.1f} rig s, {summary.get('frames', 0)} "
                 f"frames, {summary.get('applied', 0)} commands applied, "
                 f"{summary.get('refused', 0)} refused")
    if as_json:
        console.emit_json(summary)
    if server.error is not None:  # pragma: no cover - serve_forever raises directly
        raise RigFault(f"scp serve: {server.error}")


def _serve_until_signalled(server: Any, ready: Callable[[], None]) -> bool:
    """Serve until the rig time runs out or SIGINT/SIGTERM; True when stopped by a signal.
    ``ready()`` is called (the banner printed) once the handlers are installed.

    The signal only asks the loop to stop (it is not raised inside it, where it could fall
    between reading a datagram and handling it): the loop then handles every command that
    arrived before the stop, as a gateway must, and vents."""
    import signal

    stopped: list[int] = []

    def request_stop(signum: int, frame: Any) -> None:
        stopped.append(signum)
        server.request_stop()

    previous = {s: signal.signal(s, request_stop) for s in (signal.SIGINT, signal.SIGTERM)
                if signal.getsignal(s) is not signal.SIG_IGN}   # `scp serve &` keeps ignoring
    try:
        ready()
        server.serve_forever()
    except (KeyboardInterrupt, Terminated):
        stopped.append(0)
    finally:
        for s, handler in previous.items():
            signal.signal(s, handler)
    return bool(stopped)


def _endpoints(listen: str, send_to: str | None
               ) -> tuple[tuple[str, int], tuple[str, int] | None]:
    """The address to listen on and the one client's, if given."""
    listen_addr = parse_address(listen, "--listen")
    dest = parse_address(send_to, "--send-to") if send_to else None
    if dest is not None and dest[1] == 0:
        raise InputError("--send-to: port 0 is not a destination")
    return listen_addr, dest


def _check_session_duration(session: str | None, duration: float | None) -> None:
    if session is not None and not is_session_id(session):
        raise InputError(f"--session must be 1-64 letters, digits, '.', '_' or '-', "
                         f"got {session!r}")
    if duration is not None and not duration > 0:
        raise InputError(f"--duration must be positive, got {duration:g}")


def _wire_formats(wire_path: Path | None, cfg: Any, rig_path: Path
                  ) -> tuple[PoseFormat | None, CommandFormat | None]:
    """The pose and command formats of the ``--wire`` udp rig config (None: the
    server's defaults)."""
    if wire_path is None:
        return None, None
    wcfg = load_rig_config(wire_path)
    if wcfg.kind != "udp":
        raise InputError(f"{wire_path}: field 'kind' must be 'udp' for --wire")
    if list(wcfg.sensors) != list(cfg.sensors) or len(wcfg.actuators) != len(cfg.actuators):
        raise InputError(f"{wire_path}: sensors/actuators differ from {rig_path}")
    settings = UdpSettings.from_section(wcfg.section, list(wcfg.sensors),
                                        len(wcfg.actuators), wire_path)
    if not settings.pose.has_time:
        raise InputError(f"{wire_path}: field 'udp.pose.fields' needs 't' to be served")
    return settings.pose, settings.command


def _banner(name: str, address: tuple[str, int], dest: tuple[str, int] | None,
            session: str | None, speed: float) -> str:
    """The line saying where the server listens (scripts read the port from it)."""
    where = format_address(dest) if dest else "the first client"
    if session is not None:
        where += f" of session {session}"
    shown = "fast" if speed == float("inf") else f"{speed:g}x"
    return (f"scp serve: {name} listening on {format_address(address)}, "
            f"poses to {where}, speed {shown}")
