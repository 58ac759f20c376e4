"""`cushion run --plant robot --can INTERFACE:CHANNEL`: the motor bridge on a CAN bus the run does not host.

Without `--can`, `--plant robot` starts the simulated ODrive (`cushion odrive-sim`), which hosts a loopback CAN
link on a free port, and the bridge drives it. With `--can` the bridge drives whatever answers on that bus: the
real robot's ODrives (`socketcan:can0`), or a simulated ODrive someone else started
(`cushion_loopback:127.0.0.1:PORT`). The run then starts no simulator, so nothing on the bus knows the true
pose or the obstacles: no `sim/truth`, the monitor runs `--collisions none`, the summary says collisions were
not observed. A world scenario needs the robot's ranger board (`--rangers PORT`: `cushion ultrasonics --source
serial --port PORT`); what only the twin can do (its camera, a true load, a load step, faults injected into the
simulated ODrive) is refused. Every refusal is one line (ConfigError, exit 2).

`probe_can` checks, before anything starts, that the bus can be opened, so a missing interface ends the run at
once with a line naming it instead of a bridge that never arms.
"""

from __future__ import annotations

import argparse
import socket
from pathlib import Path

from services.runtime.errors import ConfigError

SYSFS_NET = Path("/sys/class/net")
ARPHRD_CAN = 280  # /sys/class/net/<dev>/type of a CAN interface (linux/if_arp.h)
IFF_UP = 0x1  # /sys/class/net/<dev>/flags: administratively up (linux/if.h)
BRING_UP = "ip link set {dev} up type can bitrate <the bitrate your ODrives use>"


def split_spec(spec: str) -> tuple[str, str]:
    """`INTERFACE:CHANNEL` -> (interface, channel); ConfigError on anything else."""
    interface, sep, channel = str(spec).partition(":")
    if not sep or not interface or not channel:
        raise ConfigError(f"--can expects INTERFACE:CHANNEL (e.g. socketcan:can0), got {spec!r}")
    return interface, channel


def check_can_args(args: argparse.Namespace) -> None:
    """The options `--can` rules out, before the scenario is resolved (`args.load_kg` still as given)."""
    rangers, can = getattr(args, "rangers", None), getattr(args, "can", None)
    if can is None:
        if rangers is not None:
            raise ConfigError("--rangers needs --plant robot --can (the real robot's ranger board); without it the "
                              "rangers are the twin's ray casts")
        return
    if args.plant != "robot":
        raise ConfigError("--can needs --plant robot (the motor bridge drives the ODrives on that bus)")
    if args.standby is not None:
        raise ConfigError("--can does not go with --standby yet: a handover to the real robot is not supported")
    split_spec(can)
    if args.load_kg is not None:
        raise ConfigError("--load-kg sets the simulated ODrive's true load; with --can there is no simulator (the "
                          "load is the user's): drop it")


def check_can_scenario(args: argparse.Namespace, spec) -> None:
    """With `--can`, a world scenario senses through the ranger board (`--rangers`); a fixed path needs none."""
    rangers = getattr(args, "rangers", None)
    if getattr(args, "can", None) is None:
        return
    if spec.kind == "world" and not rangers:
        raise ConfigError(f"scenario {args.scenario} is a world: with --can the rangers are the robot's board, give "
                          "--rangers PORT (its serial port, e.g. /dev/ttyUSB0)")
    if spec.kind != "world" and rangers:
        raise ConfigError(f"--rangers is for world scenarios; {args.scenario} is a fixed path (no rangers run)")


SIMULATORS = ("odrive", "twin")  # services that simulate a plant: none may run on a bus the run does not own


def check_can_launches(names, can: str | None) -> None:
    """With `--can`, the stack must start no simulator (a stack whose simulated ODrive is conditioned on
    `robot_up` rather than `odrive_sim` would put it on the robot's bus, answering as its ODrives; faults
    are injected there, so none can be on this run)."""
    sims = [n for n in names if n in SIMULATORS]
    if can and sims:
        raise ConfigError(f"--can {can}: this stack would start the simulator {sims[0]} on a run that drives the "
                          "ODrives on that bus (condition it on odrive_sim, as deploy/stacks/twin.toml does); "
                          "simulator faults need the simulated ODrive, --plant robot without --can")


def collisions_mode(world: bool, external_can: bool) -> str:
    """The monitor's `--collisions`: none with `--can` (no simulator: nothing on the bus knows the obstacles),
    truth in a world (a simulator's `sim/truth` must be there), auto on a fixed path."""
    return "none" if external_can else "truth" if world else "auto"


def probe_can(spec: str, sysfs: Path = SYSFS_NET) -> None:
    """Check that the CAN bus `spec` can be used, without sending anything; ConfigError naming it if not.

    socketcan: the interface exists, is a CAN interface and is up (sysfs). cushion_loopback: something hosts the
    channel (a simulated ODrive bound its port). Any other python-can interface: it opens (and is closed again).
    """
    from services.runtime.canlink import INTERFACE, open_bus, parse_channel

    interface, channel = split_spec(spec)
    if interface == INTERFACE:
        host, port = parse_channel(channel)
        with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
            try:
                s.bind((host, port))
            except OSError:
                return  # bound: the link's hub is there
        raise ConfigError(f"--can {spec}: nothing hosts this loopback CAN link (no simulated ODrive on "
                          f"{host}:{port}): start `cushion odrive-sim --can {spec}` first")
    if interface == "socketcan":
        dev = sysfs / channel
        if "/" in channel or not dev.exists():
            raise ConfigError(f"--can {spec}: no network interface {channel!r} on this machine (ip link show): "
                              "is the CAN adapter connected and its driver loaded?")
        try:
            kind = int((dev / "type").read_text().strip())
            flags = int((dev / "flags").read_text().strip(), 16)
        except (OSError, ValueError) as exc:
            raise ConfigError(f"--can {spec}: cannot read {dev}: {exc}") from None
        if kind != ARPHRD_CAN:
            raise ConfigError(f"--can {spec}: {channel} is not a CAN interface (link type {kind}, CAN is "
                              f"{ARPHRD_CAN})")
        if not flags & IFF_UP:
            raise ConfigError(f"--can {spec}: CAN interface {channel} is down: {BRING_UP.format(dev=channel)}")
        return
    open_bus(spec).shutdown()  # ConfigError naming the bus if python-can cannot open it
