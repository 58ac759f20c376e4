"""Start and stop services as separate OS processes (used by `cushion run` and the tests).

Each service is `python -m <module> ...` with its stdout/stderr in a log
file of the run directory. Processes are stopped with SIGTERM (background
processes of a non-interactive shell ignore SIGINT, docs/libraries.md), and
SIGKILL after a bound. With credentials (`Stack.security`, services.runtime.security) every process
gets its principal's `--zenoh-auth` file (never a secret on the command line) and the router the ACL.
"""

from __future__ import annotations

import os
import signal
import socket
import subprocess
import sys
import time
from dataclasses import dataclass, field
from pathlib import Path

from services.common.registry import SERVICES

from .security import Prepared

#: Service name -> Python module that runs it (the implemented services of the registry).
MODULES: dict[str, str] = {name: e.module for name, e in SERVICES.items() if e.module is not None}


def free_port() -> int:
    """A free TCP port on 127.0.0.1 (the embedded router listens there)."""
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def wait_port(port: int, timeout: float, proc: subprocess.Popen | None = None) -> bool:
    """True once 127.0.0.1:port accepts connections (False on timeout or if proc died)."""
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        if proc is not None and proc.poll() is not None:
            return False
        try:
            with socket.create_connection(("127.0.0.1", port), timeout=0.2):
                return True
        except OSError:
            time.sleep(0.02)
    return False


@dataclass
class Proc:
    name: str
    popen: subprocess.Popen
    log_path: Path

    @property
    def pid(self) -> int:
        return self.popen.pid

    def alive(self) -> bool:
        return self.popen.poll() is None

    def tail(self, n: int = 5) -> str:
        try:
            lines = self.log_path.read_text(errors="replace").strip().splitlines()
        except OSError:
            return ""
        return "\n".join(lines[-n:])


@dataclass
class Stack:
    """A set of service processes sharing one router endpoint; a context manager that stops them all."""

    log_dir: Path
    robot: str = "r1"
    endpoint: str | None = None  # connect here; None = start an embedded router on a free port
    procs: dict[str, Proc] = field(default_factory=dict)
    python: str = sys.executable
    security: Prepared | None = None  # credentials of the router and every principal; None: insecure

    def __enter__(self) -> Stack:
        self.log_dir.mkdir(parents=True, exist_ok=True)
        return self

    def __exit__(self, *exc) -> None:
        self.stop_all()

    def start_router(self, timeout: float = 15.0) -> str:
        """Start the embedded router on a free loopback port; return its endpoint.

        The router loads `deploy/zenoh/router.json5` (its 1 s lease: clients notice a frozen
        router within about that; no scouting) and `--listen` only replaces the file's endpoint.
        A frozen *client* is noticed after the lease that client advertises (its own config).
        timeout: wall s for the port to accept connections.
        """
        port = free_port()
        # mutual TLS: the name the router's certificate carries (services.runtime.security.default_addresses)
        mtls = self.security is not None and self.security.mode == "mtls"
        self.endpoint = f"tls/localhost:{port}" if mtls else f"tcp/127.0.0.1:{port}"
        proc = self.start("router", ["--listen", self.endpoint], connect=False)
        if not wait_port(port, timeout, proc.popen):
            raise RuntimeError(f"router did not start on {self.endpoint}: {proc.tail()}")
        return self.endpoint

    def start(self, name: str, args: list[str], module: str | None = None, connect: bool = True) -> Proc:
        module = module or MODULES[name.split("#")[0]]
        cmd = [self.python, "-m", module, "--robot", self.robot]
        if connect:
            if self.endpoint is None:
                raise RuntimeError("no router endpoint: call start_router() first")
            cmd += ["--connect", self.endpoint]
        cmd += list(args) + self.auth_args(name)
        log_path = self.log_dir / f"{name.replace('#', '-')}.log"
        log = open(log_path, "wb")  # noqa: SIM115 - owned by the child process
        env = dict(os.environ, PYTHONUNBUFFERED="1")
        popen = subprocess.Popen(cmd, stdout=log, stderr=subprocess.STDOUT, stdin=subprocess.DEVNULL, env=env,
                                 start_new_session=True)
        log.close()
        proc = Proc(name, popen, log_path)
        self.procs[name] = proc
        return proc

    def auth_args(self, principal: str) -> list[str]:
        """The flags that give a process `principal`'s credentials (none when the stack is insecure)."""
        return [] if self.security is None else ["--zenoh-auth", str(self.security.file(principal))]

    def client_config(self, principal: str):
        """A zenoh client config for a session of `principal` on this stack's router (tests, tools)."""
        from .bus import build_config

        return build_config(connect=[self.endpoint],
                            auth=None if self.security is None else self.security.file(principal))

    def kill(self, name: str, sig: int = signal.SIGKILL) -> None:
        self.procs[name].popen.send_signal(sig)

    def wait(self, name: str, timeout: float) -> int | None:
        try:
            return self.procs[name].popen.wait(timeout)
        except subprocess.TimeoutExpired:
            return None

    def stop(self, name: str, timeout: float = 5.0) -> int | None:
        p = self.procs[name].popen
        if p.poll() is None:
            p.send_signal(signal.SIGTERM)
            try:
                p.wait(timeout)
            except subprocess.TimeoutExpired:
                p.kill()
                p.wait(5)
        return p.returncode

    def stop_all(self, timeout: float = 5.0) -> dict[str, int | None]:
        """SIGTERM every service, then the recorder (so it records their last words), then the router.

        What does not stop within `timeout` gets SIGKILL.
        """
        codes: dict[str, int | None] = {}
        waves = [[n for n in self.procs if n not in ("recorder", "router")],
                 [n for n in ("recorder",) if n in self.procs], [n for n in ("router",) if n in self.procs]]
        for wave in waves:
            for n in wave:
                if self.procs[n].alive():
                    self.procs[n].popen.send_signal(signal.SIGTERM)
            for n in wave:
                try:
                    codes[n] = self.procs[n].popen.wait(timeout)
                except subprocess.TimeoutExpired:
                    self.procs[n].popen.kill()
                    codes[n] = self.procs[n].popen.wait(5)
        return codes
