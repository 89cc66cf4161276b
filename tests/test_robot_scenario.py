"""Scenario files: the shipped one loads; bad files fail naming the field."""

from __future__ import annotations

from pathlib import Path

import pytest
from telegrasp.executor.robot.config import RobotConfig
from telegrasp.shared.scenario import SCENARIO_DIR, ScenarioError, load_scenario, parse_scenario


def test_default_scenario_has_the_objects_the_issue_lists():
    sc = load_scenario(SCENARIO_DIR / "default.toml")
    shapes = {o.shape for o in sc.objects}
    assert {"box", "cylinder", "sphere", "mug", "cup", "urdf"} <= shapes
    cylinders = [o for o in sc.objects if o.shape == "cylinder"]
    assert any(o.rpy_deg == (0, 0, 0) for o in cylinders)  # standing
    assert any(abs(o.rpy_deg[0]) == 90 for o in cylinders)  # lying
    assert sum(o.urdf is not None and "random_urdfs" in o.urdf for o in sc.objects) >= 2
    cup = sc.object("paper_cup")
    assert cup.strength_n is not None
    assert all(o.box in {b.name for b in sc.boxes} for o in sc.objects)
    assert len({o.mass_kg for o in sc.objects}) > 3  # different weights


def test_every_shipped_scenario_loads():
    files = sorted(SCENARIO_DIR.glob("*.toml"))
    assert files
    for f in files:
        load_scenario(f)


def _obj(**kw):
    base = {"name": "thing", "shape": "box", "size_mm": [50, 50, 50], "position_mm": [0, 0],
            "mass_kg": 0.1}
    base.update(kw)
    return base


@pytest.mark.parametrize(
    "obj, needle",
    [
        (_obj(size_mm=[50, 50]), "objects[0] (thing): Value error, size_mm for shape 'box'"),
        (_obj(shape="cylinder", size_mm=[20]), "needs 2 numbers"),
        (_obj(mass_kg=-1), "objects[0] (thing).mass_kg"),
        (_obj(frictoin=0.5), "frictoin"),
        (_obj(shape="urdf", size_mm=[]), "needs a urdf"),
        (_obj(shape="blob"), "objects[0] (thing).shape"),
        (_obj(box="nowhere"), "box 'nowhere'"),
    ],
)
def test_bad_object_names_the_field(obj, needle):
    with pytest.raises(ScenarioError) as exc:
        parse_scenario({"objects": [obj]}, "test.toml")
    assert needle in str(exc.value)
    assert "test.toml" in str(exc.value)


def test_bad_toml_and_missing_file(tmp_path: Path):
    bad = tmp_path / "bad.toml"
    bad.write_text("[[objects]\nname=")
    with pytest.raises(ScenarioError, match="not valid TOML"):
        load_scenario(bad)
    with pytest.raises(ScenarioError, match="cannot read"):
        load_scenario(tmp_path / "absent.toml")


def test_duplicate_names_refused():
    with pytest.raises(ScenarioError, match="repeated"):
        parse_scenario({"objects": [_obj(), _obj()]})


def test_config_rejects_missing_scenario_and_bad_workspace(tmp_path: Path):
    with pytest.raises(ValueError, match="does not exist"):
        RobotConfig(scenario=tmp_path / "none.toml")
    with pytest.raises(ValueError, match="below"):
        RobotConfig(workspace_min_mm=(0, 0, 0), workspace_max_mm=(0, 10, 10))
    with pytest.raises(ValueError, match="solver_iterations"):
        RobotConfig(solver_iterations=1)


def test_every_config_field_is_documented():
    for name, field in RobotConfig.model_fields.items():
        assert field.description, name


def test_default_objects_rest_where_put_with_room_around_them():
    # Each object stays where the scenario puts it (a mesh is set down on the
    # table, not dropped from its bounding box) and keeps 20 mm to its
    # neighbours and the box walls, so the autonomous grasp has room.
    import numpy as np
    import pybullet as p
    from telegrasp.executor.robot.sim import Simulation

    cfg = RobotConfig()
    cfg = cfg.model_copy(update={"autonomous": cfg.autonomous.model_copy(
        update={"enabled": False})})
    with Simulation(cfg) as sim:
        c = sim.client_id
        bodies = {n: ob.body for n, ob in sim.objects.items()}
        start = {n: np.array(p.getBasePositionAndOrientation(b, physicsClientId=c)[0])
                 for n, b in bodies.items()}
        sim.run_for(3.0)
        others = {**bodies, **{f"box {n}": b for n, b in sim.boxes.items()}}
        for name, body in bodies.items():
            pos = np.array(p.getBasePositionAndOrientation(body, physicsClientId=c)[0])
            assert np.linalg.norm(pos - start[name]) < 0.002, (name, (pos - start[name]) * 1000)
            for other, ob in others.items():
                if other == name:
                    continue
                gap = min((pt[8] for pt in p.getClosestPoints(body, ob, 0.02,
                                                              physicsClientId=c)),
                          default=0.02)
                assert gap >= 0.02, f"{name} is {gap * 1000:.1f} mm from {other}"
