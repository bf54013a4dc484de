"""Issue 9: a key switch must not rebuild a table inside a period.

The node's slack runner drops the value of a slice-built generator. The weak key-table
cache alone would then free the peer key's freshly built table at once, and the
Encryptor made at the switch (``set_peer_key``) rebuilt it inside one period (the 20–40
ms stall measured at every rotation). These tests check object identity, not timing.
"""

from __future__ import annotations

import gc
import weakref
from collections.abc import Callable

import pytest

from encbilat.control import controller_matrix, signal_bounds
from encbilat.control.encrypted import EncryptedJointController
from encbilat.crypto import Encryptor, KeyPair, PlantSide, get_group
from encbilat.crypto.fastexp import FixedBaseTable, key_table, key_table_steps
from encbilat.crypto.group import generate_group
from encbilat.plant.arm import DEFAULT_ARM
from encbilat.trial.runner import CONTROLLER_PARAMS


@pytest.fixture
def record_table_builds(monkeypatch: pytest.MonkeyPatch) -> Callable[[], list[object]]:
    """Call it to start recording every FixedBaseTable built from then on (its args)."""

    def start() -> list[object]:
        built: list[object] = []
        real_init = FixedBaseTable.__init__

        def spy(self, *a, **kw):
            built.append(a)
            real_init(self, *a, **kw)

        monkeypatch.setattr(FixedBaseTable, "__init__", spy)
        return built

    return start


def _drain(gen) -> int:
    n = 0
    for _ in gen:  # the value is dropped, as the node's slack runner does
        n += 1
    return n


def test_slice_built_key_table_survives_until_its_first_user(record_table_builds) -> None:
    grp = get_group("ffdhe2048")
    kp = KeyPair.generate(grp)
    assert _drain(key_table_steps(kp.public.h, grp.p, 64, 8, chunk=256)) > 1
    gc.collect()
    built = record_table_builds()
    enc = Encryptor(kp.public, 1e6, exponent_bits=64, pool_capacity=0, table_width=8)
    assert [a for a in built if int(a[0]) == int(kp.public.h)] == []  # not rebuilt
    # handed over: the weak cache now lives as long as the encryptor, no longer
    t = enc._h_table
    assert key_table(kp.public.h, grp.p, 64, 8) is t


def test_handed_over_table_is_freed_with_its_last_user() -> None:
    grp = generate_group(128)
    kp = KeyPair.generate(grp)
    _drain(key_table_steps(kp.public.h, grp.p, 127, 8, chunk=16))
    enc = Encryptor(kp.public, 1e6, pool_capacity=0, table_width=8)
    ref = weakref.ref(enc._h_table)
    del enc
    gc.collect()
    assert ref() is None  # nothing pins a table its users have given up


def test_slice_built_plant_side_does_not_pin_its_table() -> None:
    grp = generate_group(128)
    kp = KeyPair.generate(grp)
    gen = PlantSide.build_steps(kp, [[1.0, 2.0]], chunk=16, gamma_c=1e6, gamma_p=1e6,
                                xi_bound=[10.0, 10.0])
    while True:
        try:
            next(gen)
        except StopIteration as stop:
            plant = stop.value
            break
    ref = weakref.ref(plant._h_table)
    del plant, gen
    gc.collect()
    assert ref() is None  # a retired key's table can be released (in slices) and freed


def test_peer_key_switch_uses_the_slice_built_table(record_table_builds) -> None:
    """The node's order: build the peer's rotated key in slices, then set_peer_key."""
    grp = get_group("ffdhe2048")
    prm = CONTROLLER_PARAMS["yaw"]
    bound = signal_bounds(prm, 0.01, **DEFAULT_ARM.limits["yaw"].signal_bound_kwargs(f_max=2.0))
    phi = controller_matrix(prm, 0.01)
    kl, kf = KeyPair.generate(grp), KeyPair.generate(grp)
    lead = EncryptedJointController(phi, "leader", own_keypair=kl, peer_public_key=kf.public,
                                    xi_bound=bound, joint="yaw")
    kf1 = KeyPair.generate(grp, epoch=1)
    lead.note_peer_key(kf1.public)
    assert _drain(lead.prepare_peer_key_steps(kf1.public, chunk=512)) > 1
    gc.collect()
    built = record_table_builds()
    lead.set_peer_key(kf1.public)  # what the node's done-callback calls (no handle)
    assert built == []  # the switch builds nothing
    assert lead.peer_epoch == 1
    assert lead.outgoing(0.1, 0).epoch == 1


def test_peer_key_build_goes_ahead_of_our_own_rotation() -> None:
    """Both nodes rotate at once: the peer's key (short) must not wait for our own (long).

    The peer retires its old key after its grace window; if our table of its new key
    waited behind our own key's 23 MB table in the slack queue (slices starve on a
    loaded host), we would still send under the retired key and the peer would hold.
    """
    from encbilat.node.loop import RealtimeNode

    node = RealtimeNode.__new__(RealtimeNode)  # only the slack queue under test
    own_build = iter(range(1000))
    node._slack = [("key_rotation", own_build, lambda exc: None)]
    node._ctrl = {}
    node._peer_pk = None
    node._prepare_peer_key(KeyPair.generate(generate_group(64)).public)
    assert [name for name, _, _ in node._slack] == ["peer_key", "key_rotation"]
    assert node._slack[1][1] is own_build  # our own build resumes where it was
