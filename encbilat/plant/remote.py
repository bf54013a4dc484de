"""Remote arm bridge: an arm behind a small TCP protocol, and the driver that speaks it.

``encbilat arm-sim --listen 127.0.0.1:47100 --role follower --scenario hard-contact``
runs a simulated arm as its own process. A real lab's hardware bridge can speak the
same protocol (a few dozen lines in any language) and the nodes drive it unchanged
with ``"driver": {"kind": "remote", "address": "HOST:PORT"}``.

Protocol (TCP, one client at a time, ``TCP_NODELAY``, big-endian, request/response).
Each request is one opcode byte and a fixed payload; each response starts with a
status byte (0 ok; 1 error, followed by a u16 length and a UTF-8 message).

=======  ==================  ===============================================
opcode   request payload     ok response payload
=======  ==================  ===============================================
``H``    —                   u8 protocol version (1), u8 joints (2), then per
                             joint (yaw, pitch) f64 theta_min [rad], f64
                             theta_max [rad], f64 current_max [A], f64
                             omega_max [rad/s], f64 tau_max [Nm]
``E``    —                   — (enable the amplifiers)
``D``    —                   — (disable: zero current, amplifiers off)
``R``    —                   f64 × 2 angles [rad] (yaw, pitch)
``W``    f64 × 2 currents    u8 × 2 saturated flags (held until the next write)
``A``    f64 dt [s]          — (simulators: let dt of plant time pass;
                             hardware: ignore, time passes by itself)
``S``    f64 × 2, f64 dt     u8 × 2 saturated, f64 × 2 angles: W, A, R at once
``B``    u8 engaged (0/1)    — (holding brake; a bridge without one ignores it;
                             a simulator restarts its scenario clock on release)
``Q``    —                   — (close the connection)
=======  ==================  ===============================================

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

from encbilat.errors import DriverError
from encbilat.plant.driver import ArmLimits, BrakedArm, JointLimits

__all__ = ["PROTOCOL_VERSION", "ArmServer", "RemoteArmDriver"]

PROTOCOL_VERSION = 1
_F2 = struct.Struct(">2d")
_F3 = struct.Struct(">3d")
_F1 = struct.Struct(">d")
_F5 = struct.Struct(">5d")
_HELLO_BYTES = 2 + 2 * _F5.size


def _recv_exact(sock: socket.socket, n: int) -> bytes:
    buf = bytearray()
    while len(buf) < n:
        chunk = sock.recv(n - len(buf))
        if not chunk:
            raise ConnectionError("connection closed")
        buf += chunk
    return bytes(buf)


def _limits_of(arm: Any) -> bytes:
    lim = arm.limits
    return b"".join(
        _F5.pack(
            float(j.theta_min),
            float(j.theta_max),
            float(j.current_max),
            float(j.omega_max),
            float(j.tau_max),
        )
        for j in (lim.yaw, lim.pitch)
    )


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
        resp = self._call(b"H", _HELLO_BYTES)
        version, joints = resp[0], resp[1]
        if version != PROTOCOL_VERSION or joints != 2:
            raise DriverError(
                f"arm bridge speaks protocol v{version} with {joints} joints; "
                f"expected v{PROTOCOL_VERSION} with 2"
            )
        yaw = JointLimits(*_F5.unpack(resp[2 : 2 + _F5.size]))
        pitch = JointLimits(*_F5.unpack(resp[2 + _F5.size :]))
        self._limits = ArmLimits(yaw=yaw, pitch=pitch)
        self._enabled = False
        self._saturated = (False, False)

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
    def saturated(self) -> tuple[bool, bool]:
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

    def read_angles(self) -> tuple[float, float]:
        """Joint angles (yaw, pitch) in rad."""
        return _F2.unpack(self._call(b"R", 16))

    def write_currents(self, i_yaw: float, i_pitch: float) -> None:
        """Command currents in A, held until the next write."""
        flags = self._call(b"W" + _F2.pack(float(i_yaw), float(i_pitch)), 2)
        self._saturated = (bool(flags[0]), bool(flags[1]))

    def advance(self, dt: float) -> None:
        """Let dt seconds of plant time pass (a hardware bridge ignores this)."""
        self._call(b"A" + _F1.pack(float(dt)))

    def set_brake(self, engaged: bool) -> None:
        """Engage or release the holding brake (ignored by bridges without one)."""
        self._call(b"B" + bytes([1 if engaged else 0]))

    def step(self, i_yaw: float, i_pitch: float, dt: float) -> tuple[float, float]:
        """Write, advance and read in one round trip; returns the new angles."""
        out = self._call(b"S" + _F3.pack(float(i_yaw), float(i_pitch), float(dt)), 18)
        self._saturated = (bool(out[0]), bool(out[1]))
        return _F2.unpack(out[2:])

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
            self.arm.write_currents(0.0, 0.0)
        with contextlib.suppress(Exception):
            self.arm.disable()

    def _serve(self, conn: socket.socket) -> None:
        handlers = {
            b"H": (0, self._hello),
            b"E": (0, self._enable),
            b"D": (0, self._disable),
            b"R": (0, self._read),
            b"W": (16, self._write),
            b"A": (8, self._advance),
            b"S": (24, self._step), b"B": (1, self._brake),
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

    def _hello(self, _: bytes) -> bytes:
        return bytes([PROTOCOL_VERSION, 2]) + _limits_of(self.arm)

    def _enable(self, _: bytes) -> bytes:
        self.arm.enable()
        return b""

    def _disable(self, _: bytes) -> bytes:
        self.arm.disable()
        return b""

    def _read(self, _: bytes) -> bytes:
        a = self.arm.read_angles()
        return _F2.pack(float(a[0]), float(a[1]))

    def _write(self, payload: bytes) -> bytes:
        c0, c1 = _F2.unpack(payload)
        if not (math.isfinite(c0) and math.isfinite(c1)):
            raise DriverError("currents must be finite")
        self.arm.write_currents(c0, c1)
        sat = tuple(getattr(self.arm, "saturated", (False, False)))
        return bytes([int(bool(sat[0])), int(bool(sat[1]))])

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
        c0, c1, dt = _F3.unpack(payload)
        flags = self._write(_F2.pack(c0, c1))
        self._advance(_F1.pack(dt))
        return flags + self._read(b"")

    def close(self) -> None:
        """Stop serving and release the port."""
        self._stop.set()
        self._srv.close()
