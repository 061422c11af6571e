"""Plans: the fixture plans expand to the protocol they describe, orders cut travel, and every error names its field."""

import subprocess
import sys

import numpy as np
import pytest

from xray6d.acquire.order import estimate_s, order_frames
from xray6d.acquire.plan import load_plan
from xray6d.errors import ConfigError
from tests.conftest import FIXTURES, ROOT

PLANS = FIXTURES / "plans"
SMOKE = (PLANS / "smoke.yaml").read_text()


@pytest.fixture(scope="module")
def cube_sides():
    return load_plan(PLANS / "cube_sides.yaml")


def test_cube_sides_is_the_papers_protocol(cube_sides):
    p = cube_sides
    assert len(p.frames) == 6000 and len({f.id for f in p.frames}) == 6000
    X = np.array([[f.state.rx, f.state.ry, f.state.rz] for f in p.frames])
    steps = np.arange(-45, 46, 10)
    for k in range(3):
        assert set(np.unique(X[:, k])) == set(steps)
    for side in range(6):
        angles = {(f.state.rx, f.state.ry, f.state.rz) for f in p.frames if f.placement == side}
        assert len(angles) == 1000
    S = np.array([[f.state.sid, f.state.fov, f.state.tx, f.state.ty, f.state.tz] for f in p.frames])
    for col, (lo, hi) in enumerate([(950, 1230), (156, 484), (-40, 40), (-40, 40), (660, 740)]):
        assert lo <= S[:, col].min() and S[:, col].max() <= hi
        assert S[:, col].max() - S[:, col].min() > 0.95 * (hi - lo)  # spread over the range, not stuck
    # Placements come one after another, in plan order.
    assert [f.placement for f in p.frames] == sorted(f.placement for f in p.frames)


def test_states_do_not_depend_on_the_order(cube_sides, tmp_path):
    lex = tmp_path / "lex.yaml"
    lex.write_text((PLANS / "cube_sides.yaml").read_text().replace("order: nearest", "order: lexicographic")
                   .replace("../", str(FIXTURES) + "/"))
    other = load_plan(lex)
    assert {f.id: f.state for f in other.frames} == {f.id: f.state for f in cube_sides.frames}
    assert [f.id for f in other.frames] != [f.id for f in cube_sides.frames]


def test_nearest_and_serpentine_orders_beat_lexicographic(cube_sides):
    p = cube_sides
    lex = p.lexicographic()
    serp = order_frames(lex, p.carm, "serpentine", (10, 10, 10), 1)
    assert estimate_s(p.carm, p.frames) < 0.7 * estimate_s(p.carm, lex)
    assert estimate_s(p.carm, serp) < estimate_s(p.carm, lex)
    # In a serpentine, consecutive states of a placement differ by one step of one stepped axis.
    for a, b in zip(serp[:999], serp[1:1000], strict=True):
        d = np.abs(np.subtract([a.state.rx, a.state.ry, a.state.rz], [b.state.rx, b.state.ry, b.state.rz]))
        assert sorted(d) == [0, 0, 10]


@pytest.mark.parametrize("name", ["smoke", "cube_sides", "screw_train", "screw_phantom_test"])
def test_every_fixture_plan_loads(name):
    p = load_plan(PLANS / f"{name}.yaml")
    assert p.frames and p.digest


def _plan(tmp_path, text):
    path = tmp_path / "plan.yaml"
    path.write_text(text.replace("../", str(FIXTURES) + "/"))
    return path


@pytest.mark.parametrize("edit, field, words", [
    (("seed: 1", "seed: 1\ncolour: red"), "colour", "unknown key"),
    (("seed: 1", "seed: one"), "seed", "valid integer"),
    (("sid: {uniform: [950, 1230]}", "sid: {uniform: [900, 1230]}"), "grid.sid.uniform",
     "900 is outside the generic-ceiling-c-arm range [950, 1230]"),
    (("rx: {values: [-20, 20]}", "rx: {start: -20, stop: 95, step: 5}"), "grid.rx.stop",
     "95 is outside the generic-ceiling-c-arm range [-90, 90]"),
    (("objects/cube.yaml", "objects/nope.yaml"), "object", "file not found"),
    (('side_up: "+z"', 'side_up: "up"'), "placements.0", "side_up 'up' unknown"),
    (("rz: {values: [10]}", "rz: {values: [10], uniform: [0, 1]}"), "grid.rz", "exactly one of"),
    (("order: nearest", "order: random"), "order", "'nearest', 'serpentine' or 'lexicographic'"),
])
def test_each_class_of_plan_error_names_file_field_value(tmp_path, edit, field, words):
    path = _plan(tmp_path, SMOKE.replace(*edit))
    with pytest.raises(ConfigError) as e:
        load_plan(path)
    assert str(path) in str(e.value) and e.value.field == field and words in str(e.value)


def test_acquire_plan_prints_count_order_and_both_estimates():
    r = subprocess.run([sys.executable, "-m", "xray6d.acquire.cli", "plan", str(PLANS / "cube_sides.yaml")], cwd=ROOT,
                       capture_output=True, text=True, timeout=120)
    assert r.returncode == 0, r.stderr
    assert "6000" in r.stdout and "nearest" in r.stdout and "lexicographic order would take" in r.stdout


def test_acquire_plan_bad_plan_exits_2_with_one_line(tmp_path):
    path = _plan(tmp_path, SMOKE.replace("seed: 1", "seed: 1\ncolour: red"))
    r = subprocess.run([sys.executable, "-m", "xray6d.acquire.cli", "plan", str(path)], cwd=ROOT, capture_output=True,
                       text=True, timeout=120)
    assert r.returncode == 2 and r.stderr.strip().count("\n") == 0 and "colour: unknown key" in r.stderr
