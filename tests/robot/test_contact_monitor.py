"""The contact monitor's fast path: the table of geom-pair verdicts says exactly what the contact rules say.

``Simulation._check_contacts`` looks every contact up in a table built for the current contact policy and holdings
and runs the rules (``_check_contacts_of``) only on the contacts the table flags. Here random contact lists, under
random policies, holdings and baselines, must end the same way (the same exception and message, or none) whether
the rules see every contact or only the flagged ones.
"""

from __future__ import annotations

import numpy as np
import pytest

from ctm_mcp.robot import KitchenRobot
from ctm_mcp.robot.sim import ContactPolicy, ObjectDropped, UnsafeContact


def _outcome(check, pairs, dists):
    try:
        check(pairs, dists)
    except (UnsafeContact, ObjectDropped) as exc:
        return type(exc).__name__, str(exc)
    return None


@pytest.mark.parametrize("scene", ["coke on table, pepsi on table, apple on user", "coke on table", "nav only"])
def test_the_verdict_table_agrees_with_the_rules(scene):
    sim = KitchenRobot(scene, seed=0).sim
    rng = np.random.default_rng(0)
    m = sim.model
    collidable = np.array([g for g in range(m.ngeom) if m.geom_contype[g] or m.geom_conaffinity[g]])
    # Geom pairs that are likely to break a rule, and that the table must therefore get right: robot and held
    # objects against everything.
    robot = collidable[sim._geom_class[collidable] == 1]
    objects = [sim.object_geom[o] for o in sim.object_names]
    locations = [None, *sorted(set(sim.location_of_geom.values()))]
    outcomes = set()
    for trial in range(600):
        sim.held = {h: (rng.choice([None, *sim.object_names]) if rng.random() < 0.6 else None) for h in ("left",
                                                                                                         "right")}
        if sim.held["left"] is not None and sim.held["left"] == sim.held["right"]:
            sim.held["right"] = None
        sim.contact_policy = ContactPolicy(grasp_target=rng.choice([None, *sim.object_names]),
                                           place_surface=locations[rng.integers(len(locations))])
        n = int(rng.integers(1, 9))
        first = rng.choice(np.concatenate([robot, np.array(objects, dtype=int), collidable]), size=n)
        second = rng.choice(collidable, size=n)
        second[rng.random(n) < 0.2] = m.geom("floor").id       # a held object on the floor: dropped
        pairs = np.stack([first, second], axis=1).astype(np.int32)
        dists = rng.uniform(-0.03, 0.001, size=n)
        sim._contact_baseline = {(int(min(g)), int(max(g))): float(d) + rng.uniform(-0.02, 0.02)
                                 for g, d in zip(pairs, dists) if rng.random() < 0.3}
        flagged = np.flatnonzero(sim._contact_verdicts()[pairs[:, 0], pairs[:, 1]])
        expected = _outcome(sim._check_contacts_of, pairs, dists)
        got = _outcome(sim._check_contacts_of, pairs[flagged], dists[flagged])
        assert got == expected, (trial, pairs.tolist(), sim.held, sim.contact_policy)
        outcomes.add(None if expected is None else expected[0])
    # The trials reached every ending: no accident, an unsafe contact, a dropped object (when there is one).
    assert outcomes == ({None, "UnsafeContact", "ObjectDropped"} if objects else {None, "UnsafeContact"})
