"""Remote arm bridge: an arm behind a small TCP protocol, and the driver that speaks it.

``encbilat arm-sim --listen 127.0.0.1:47100 --role follower --scenario hard-contact``
runs a simulated arm as its own process. A real lab's hardware bridge can speak the
same protocol (a few dozen lines in any language) and the nodes drive it unchanged
with ``"driver": {"kind": "remote", "address": "HOST:PORT"}``.

Protocol version 2 (TCP, one client at a time, ``TCP_NODELAY``, big-endian,
request/response) for an arm of N joints. Each request is one opcode byte and a payload;
each response starts with a status byte (0 ok; 1 error, followed by a u16 length and a
UTF-8 message). After the hello, N is fixed for the connection.

=======  ==================  ===============================================
opcode   request payload     ok response payload
=======  ==================  ===============================================
``V``    u8 client version   u8 protocol version (2), u8 joints N, then per
         (2)                 joint (in order) u8 name length, the name
                             (UTF-8), f64 theta_min [rad], f64 theta_max
                             [rad], f64 current_max [A], f64 omega_max
                             [rad/s], f64 tau_max [Nm]
``E``    —                   — (enable the amplifiers)
``D``    —                   — (disable: zero current, amplifiers off)
``R``    —                   f64 × N angles [rad]
``W``    f64 × N currents    u8 × N saturated flags (held until the next write)
``A``    f64 dt [s]          — (simulators: let dt of plant time pass;
                             hardware: ignore, time passes by itself)
``S``    f64 × N, f64 dt     u8 × N saturated, f64 × N angles: W, A, R at once
``B``    u8 engaged (0/1)    — (holding brake; a bridge without one ignores it;
                             a simulator restarts its scenario clock on release)
``Q``    —                   — (close the connection)
=======  ==================  ===============================================

Version 1 (hello opcode ``H``, exactly two joints) is refused: a v2 bridge answers ``H``
with an error naming the versions, and the v2 driver refuses a bridge that does not
answer ``V`` or reports another version.

A bridge must enforce its own current limits whatever it is sent, and go to zero
current when the connection drops.
"""

from __future__ import annotations

import contextlib
import math
import socket
import struct
import threading
from typing import Any

import numpy as np
import numpy.typing as npt

from encbilat.errors import DriverError
from encbilat.plant.driver import ArmLimits, BrakedArm, JointLimits, current_vector

__all__ = ["PROTOCOL_VERSION", "ArmServer", "RemoteArmDriver"]

PROTOCOL_VERSION = 2
_F1 = struct.Struct(">d")
_F5 = struct.Struct(">5d")
_MAX_JOINTS = 32


def _recv_exact(sock: socket.socket, n: int) -> bytes:
    buf = bytearray()
    while len(buf) < n:
        chunk = sock.recv(n - len(buf))
        if not chunk:
            raise ConnectionError("connection closed")
        buf += chunk
    return bytes(buf)


def _hello_of(arm: Any) -> bytes:
    lim = arm.limits
    out = bytearray([PROTOCOL_VERSION, len(lim)])
    for name, j in lim.items():
        raw = name.encode()
        out += bytes([len(raw)]) + raw
        out += _F5.pack(float(j.theta_min), float(j.theta_max), float(j.current_max),
                        float(j.omega_max), float(j.tau_max))  # fmt: skip
    return bytes(out)


def _floats(n: int) -> struct.Struct:
    return struct.Struct(f">{n}d")


class RemoteArmDriver:
    """Client side: an :class:`~encbilat.plant.ArmDriver` over the TCP bridge.

    Example:
        >>> # arm = RemoteArmDriver("127.0.0.1", 47100); arm.enable(); arm.read_angles()
    """

    simulated = True  # advance(dt) is forwarded; a hardware bridge ignores it

    def __init__(self, host: str, port: int, *, timeout: float = 2.0) -> None:

        try:
            self._sock = socket.create_connection((host, port), timeout=timeout)
        except OSError as exc:
            raise DriverError(f"cannot reach arm bridge at {host}:{port}: {exc}") from None
        self._sock.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
        try:
            head = self._call(b"V" + bytes([PROTOCOL_VERSION]), 2)
        except DriverError as exc:
            self._sock.close()
            raise DriverError(
                f"arm bridge at {host}:{port} does not speak protocol v{PROTOCOL_VERSION} "
                f"({exc}); fix: upgrade the bridge (v1, two fixed joints, is no longer "
                "supported)"
            ) from None
        version, n = head[0], head[1]
        if version != PROTOCOL_VERSION or not 1 <= n <= _MAX_JOINTS:
            self._sock.close()
            raise DriverError(
                f"arm bridge speaks protocol v{version} with {n} joints; "
                f"expected v{PROTOCOL_VERSION} with 1..{_MAX_JOINTS}"
            )
        names, lims = [], []
        for _ in range(n):
            ln = _recv_exact(self._sock, 1)[0]
            names.append(_recv_exact(self._sock, ln).decode("utf-8", "replace"))
            lims.append(JointLimits(*_F5.unpack(_recv_exact(self._sock, _F5.size))))
        self._limits = ArmLimits(tuple(lims), names=tuple(names))
        self._n = n
        self._fn = _floats(n)
        self._fn1 = _floats(n + 1)
        self._enabled = False
        self._saturated: tuple[bool, ...] = (False,) * n

    def _call(self, request: bytes, expect: int = 0) -> bytes:
        try:
            self._sock.sendall(request)
            status = _recv_exact(self._sock, 1)[0]
            if status != 0:
                (n,) = struct.unpack(">H", _recv_exact(self._sock, 2))
                raise DriverError(
                    "arm bridge: " + _recv_exact(self._sock, n).decode("utf-8", "replace")
                )
            return _recv_exact(self._sock, expect) if expect else b""
        except (OSError, ConnectionError) as exc:
            raise DriverError(f"arm bridge connection failed: {exc}") from None

    @property
    def limits(self) -> Any:
        """The arm's :class:`~encbilat.plant.ArmLimits` as reported by the bridge."""
        return self._limits

    @property
    def enabled(self) -> bool:
        """Whether :meth:`enable` was called (and not :meth:`disable` since)."""
        return self._enabled

    @property
    def saturated(self) -> tuple[bool, ...]:
        """Whether the bridge clamped the last write, per joint."""
        return self._saturated

    def enable(self) -> None:
        """Enable the amplifiers."""
        self._call(b"E")
        self._enabled = True

    def disable(self) -> None:
        """Zero current and disable the amplifiers."""
        self._call(b"D")
        self._enabled = False

    def read_angles(self) -> npt.NDArray[np.float64]:
        """Joint angles in rad (joint order)."""
        return np.array(self._fn.unpack(self._call(b"R", 8 * self._n)))

    def write_currents(self, i: npt.ArrayLike, *more: float) -> None:
        """Command currents in A (an array over the joints), held until the next write."""
        c = current_vector(self._n, i, more)
        flags = self._call(b"W" + self._fn.pack(*c), self._n)
        self._saturated = tuple([bool(f) for f in flags])

    def advance(self, dt: float) -> None:
        """Let dt seconds of plant time pass (a hardware bridge ignores this)."""
        self._call(b"A" + _F1.pack(float(dt)))

    def set_brake(self, engaged: bool) -> None:
        """Engage or release the holding brake (ignored by bridges without one)."""
        self._call(b"B" + bytes([1 if engaged else 0]))

    def step(self, i: npt.ArrayLike, dt: float) -> npt.NDArray[np.float64]:
        """Write, advance and read in one round trip; returns the new angles."""
        c = current_vector(self._n, i, ())
        n = self._n
        out = self._call(b"S" + self._fn1.pack(*c, float(dt)), n + 8 * n)
        self._saturated = tuple([bool(f) for f in out[:n]])
        return np.array(self._fn.unpack(out[n:]))

    def close(self) -> None:
        """Close the connection (the bridge then zeroes its current)."""
        with contextlib.suppress(OSError):
            self._sock.sendall(b"Q")
        self._sock.close()


class ArmServer:
    """Server side: serve any arm driver object over the bridge protocol.

    ``arm`` needs ``enable()``, ``disable()``, ``read_angles()``,
    ``write_currents(c)``, ``advance(dt)`` and ``limits``.
    """

    def __init__(self, arm: Any, host: str = "127.0.0.1", port: int = 0) -> None:
        self.arm = arm
        family = socket.AF_INET6 if ":" in host else socket.AF_INET
        self._srv = socket.socket(family, socket.SOCK_STREAM)
        self._srv.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
        self._srv.bind((host, port))
        self._srv.listen(1)
        self.address = self._srv.getsockname()[:2]
        self._stop = threading.Event()
        self.requests = 0
        self._n = len(arm.limits)
        self._fn = _floats(self._n)
        self._fn1 = _floats(self._n + 1)

    def serve_forever(self) -> None:
        """Accept one client at a time until :meth:`close`."""
        self._srv.settimeout(0.2)
        while not self._stop.is_set():
            try:
                conn, _ = self._srv.accept()
            except TimeoutError:
                continue
            except OSError:
                return
            with conn:
                conn.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
                conn.settimeout(None)
                self._serve(conn)
            self._safe_off()

    def _safe_off(self) -> None:
        # The bridge must always reach zero current, whatever state the arm is in.
        with contextlib.suppress(Exception):
            self.arm.write_currents(np.zeros(self._n))
        with contextlib.suppress(Exception):
            self.arm.disable()

    def _serve(self, conn: socket.socket) -> None:
        n = self._n
        handlers = {
            b"V": (1, self._hello),
            b"H": (0, self._hello_v1),
            b"E": (0, self._enable),
            b"D": (0, self._disable),
            b"R": (0, self._read),
            b"W": (8 * n, self._write),
            b"A": (8, self._advance),
            b"S": (8 * n + 8, self._step), b"B": (1, self._brake),
        }
        while not self._stop.is_set():
            try:
                op = conn.recv(1)
            except OSError:
                return
            if not op or op == b"Q":
                return
            self.requests += 1
            if op not in handlers:
                self._error(conn, f"unknown opcode {op!r}")
                return
            size, handler = handlers[op]
            try:
                payload = _recv_exact(conn, size) if size else b""
            except (OSError, ConnectionError):
                return
            try:
                out = handler(payload)
            except Exception as exc:  # any arm error goes back to the client
                self._error(conn, str(exc) or type(exc).__name__)
                continue
            try:
                conn.sendall(b"\x00" + out)
            except OSError:
                return

    @staticmethod
    def _error(conn: socket.socket, message: str) -> None:
        data = message.encode()[:1000]
        try:
            conn.sendall(b"\x01" + struct.pack(">H", len(data)) + data)
        except OSError:
            pass

    def _hello(self, payload: bytes) -> bytes:
        if payload[0] != PROTOCOL_VERSION:
            raise DriverError(f"client speaks protocol v{payload[0]}; this bridge speaks "
                              f"v{PROTOCOL_VERSION} only")  # fmt: skip
        return _hello_of(self.arm)

    def _hello_v1(self, _: bytes) -> bytes:
        raise DriverError(f"protocol v1 (hello 'H', two joints) is not supported; this bridge "
                          f"speaks v{PROTOCOL_VERSION} (hello 'V'); fix: upgrade the driver")

    def _enable(self, _: bytes) -> bytes:
        self.arm.enable()
        return b""

    def _disable(self, _: bytes) -> bytes:
        self.arm.disable()
        return b""

    def _read(self, _: bytes) -> bytes:
        a = np.asarray(self.arm.read_angles(), dtype=np.float64).reshape(-1)
        return self._fn.pack(*a.tolist())

    def _write(self, payload: bytes) -> bytes:
        c = self._fn.unpack(payload)
        if not all(math.isfinite(v) for v in c):
            raise DriverError("currents must be finite")
        self.arm.write_currents(np.array(c))
        return bytes([int(bool(s)) for s in self.arm.saturated])

    def _advance(self, payload: bytes) -> bytes:
        (dt,) = _F1.unpack(payload)
        if not (0.0 < dt <= 1.0):
            raise DriverError(f"advance dt must be within (0, 1] s; got {dt}")
        self.arm.advance(dt)
        return b""

    def _brake(self, payload: bytes) -> bytes:
        if isinstance(self.arm, BrakedArm):  # an arm without a brake ignores it
            self.arm.set_brake(bool(payload[0]))
        return b""

    def _step(self, payload: bytes) -> bytes:
        *c, dt = self._fn1.unpack(payload)
        flags = self._write(self._fn.pack(*c))
        self._advance(_F1.pack(dt))
        return flags + self._read(b"")

    def close(self) -> None:
        """Stop serving and release the port."""
        self._stop.set()
        self._srv.close()
