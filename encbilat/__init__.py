"""encbilat — encrypted four-channel bilateral teleoperation.

The library (this package) needs only numpy, scipy and gmpy2; the lab server lives in
the separate ``server`` package and is installed with the ``[server]`` extra.

Subpackages, one concept per module:

- :mod:`encbilat.crypto` — ElGamal over safe-prime groups, encoding, the encrypted
  controller product, fast paths, key rotation and dynamic keys.
- :mod:`encbilat.control` — DOB, RFOB, PD position control, the controller matrix Φ,
  plaintext and encrypted controllers behind one interface.
- :mod:`encbilat.plant` — simulated two-axis arms, environments, operators, the
  hardware driver protocol.
- :mod:`encbilat.link` — packets, authentication, replay window, transports.
- :mod:`encbilat.node` — one side (leader or follower) in real time.
- :mod:`encbilat.trial` — scenarios, the lock-step runner, metrics, identification.
"""

__version__ = "0.1.0"

__all__ = ["__version__"]
