"""The twin search's library (models/search_library.py): built from what inserted, nearest by what
the robot knows, refused with the fix when unusable, and a proposal the search can win with."""

import json

import numpy as np
import pytest

from models import search_library
from models.insertion_policy import DEFAULT_POLICY_PATH, load_policy
from models.search_library import Library, LibraryError, features, from_logs
from models.twin_search import SearchConfig, TwinSearch, head_x_estimate
from sim.env import DLOInsertionEnv, TaskConfig
from sim.materials import RopeMaterial
from tests.test_twin_search import SMALL, Shifted, knowledge, scene_of


def _line(success, action, f=50.0, theta=0.5, centre=(0.2, 0.0, 0.3), head_x=0.0):
    return {
        "success": success,
        "f_estimate_per_m": f,
        "action": action,
        "knowledge": {"ring_angle_rad": theta, "ring_centre_m": list(centre), "head_x_m": head_x},
    }


def test_a_library_holds_the_inserted_scenes_only_and_reads_back(tmp_path):
    log = tmp_path / "log.jsonl"
    lines = [
        _line(True, [0.1] * 7),
        _line(False, [0.2] * 7),
        _line(True, None),  # nothing was plannable: nothing executed
        _line(True, [0.3] * 7, f=5.0, theta=1.0),
    ]
    log.write_text("".join(json.dumps(x) + "\n" for x in lines))
    lib, counts = from_logs([log])
    assert counts == {"lines": 4, "inserted": 2, "without_action": 1} and len(lib) == 2
    back = search_library.load(lib.save(tmp_path / "lib.npz"), "arm")
    np.testing.assert_allclose(back.actions, [[0.1] * 7, [0.3] * 7], atol=1e-6)
    np.testing.assert_allclose(back.features[1], features(1.0, 5.0, (0.2, 0.0, 0.3), 0.0), atol=1e-6)


def test_nearest_is_by_scaled_distance_in_what_the_robot_knows():
    here = features(0.5, 50.0, (0.20, 0.0, 0.30), 0.0)
    lib = Library(
        np.stack(
            [
                features(0.5, 100.0, (0.20, 0.0, 0.30), 0.0),  # f twice: log 0.69 / 0.25 = 2.8 units
                features(0.5, 50.0, (0.23, 0.0, 0.30), 0.0),  # 3 cm: 1.5 units
                features(0.7, 50.0, (0.20, 0.0, 0.30), 0.0),  # 0.2 rad: 2 units
            ]
        ),
        np.array([[0.0] * 7, [0.5] * 7, [-0.5] * 7]),
        "arm",
    )
    np.testing.assert_allclose(lib.nearest(here, 2), [[0.5] * 7, [-0.5] * 7])
    assert lib.nearest(here, 0).shape == (0, 7) and lib.nearest(here, 9).shape == (3, 7)


def test_unusable_libraries_are_refused_with_the_fix(tmp_path):
    with pytest.raises(LibraryError, match="dlo policy library"):
        search_library.load(tmp_path / "missing.npz")
    bad = tmp_path / "bad.npz"
    bad.write_bytes(b"not a zip")
    with pytest.raises(LibraryError, match="not a search library"):
        search_library.load(bad)
    lib = Library(np.zeros((1, 4)), np.zeros((1, 7)), "paper")
    with pytest.raises(LibraryError, match="'paper'-layout"):
        search_library.load(lib.save(tmp_path / "paper.npz"), "arm")
    with pytest.raises(LibraryError, match="in \\[-1, 1\\]"):
        Library(np.zeros((1, 4)), np.full((1, 7), 2.0), "arm")
    old = tmp_path / "old.jsonl"
    old.write_text(json.dumps({"success": True, "f_estimate_per_m": 1.0}) + "\n")
    with pytest.raises(LibraryError, match="re-run the evaluation"):
        from_logs([old])


def test_the_cli_builds_a_library_and_eval_refuses_a_bad_one(tmp_path, capsys):
    from workbench.cli import main as dlo

    log = tmp_path / "log.jsonl"
    log.write_text(json.dumps(_line(True, [0.1] * 7)) + "\n")
    out = tmp_path / "lib.npz"
    assert dlo(["policy", "library", "--from-log", str(log), "--out", str(out), "--json"]) == 0
    assert json.loads(capsys.readouterr().out)["entries"] == 1 and out.is_file()
    bad = tmp_path / "bad.npz"
    bad.write_bytes(b"x")
    args = ["policy", "eval", "--method", "twin-search", "--theta", "rand", "--episodes", "2"]
    assert dlo(args + ["--library", str(bad)]) == 2
    assert "not a search library" in capsys.readouterr().err


@pytest.mark.slow
def test_the_search_wins_with_a_library_primitive_where_its_own_proposals_miss(tmp_path):
    """A policy shifted off the hole misses a stiff rope's scene; the small search alone finds
    nothing that inserts; with a library holding the unshifted policy's action for a scene like this
    one (and a decoy from a floppy rope) it proposes it, verifies it and returns what inserts."""
    policy = load_policy(DEFAULT_POLICY_PATH)
    material = RopeMaterial(1e-4, 1e-2, radius_m=0.002)
    know = knowledge(theta=0.4, ei=1e-4, rho=1e-2)
    offset = np.zeros(7)
    offset[[3, 4]] = 1.5  # the end pose far to the side: the shifted policy's action misses
    good = np.tanh(TwinSearch(policy, SMALL).policy_gaussian([know])[0][0])
    here = features(know.ring_angle_rad, know.flexibility_per_m, know.ring_centre_m, head_x_estimate(know.rope_m))
    decoy = features(know.ring_angle_rad, 150.0, know.ring_centre_m, 0.0)
    lib = Library(np.stack([decoy, here + [0.02, 0.05, 0.002, 0.0]]), np.stack([-good, good]), "arm")
    path = lib.save(tmp_path / "lib.npz")
    config = SearchConfig(**{**SMALL.__dict__, "library": str(path), "library_members": 1})
    alone = TwinSearch(Shifted(policy, offset), SearchConfig(**{**SMALL.__dict__, "library": "none"}))
    with_lib = TwinSearch(Shifted(policy, offset), config)
    d0, d1 = alone.decide(know, seed=0), with_lib.decide(know, seed=0)
    assert [o for o in d1.candidates.tolist() if np.allclose(o, good, atol=1e-6)], "the library's member is proposed"
    assert not any(np.allclose(c, -good) for c in d1.candidates), "only the nearest member"
    truth = DLOInsertionEnv(3, TaskConfig(flexibility="none"))
    truth.set_scenes(
        {k: np.concatenate([v] * 3) if k != "materials" else v * 3 for k, v in scene_of(know, material).items()}
    )
    _, infos = truth.step_batch(np.stack([d1.policy_action, d0.action, d1.action]))
    assert not infos[0]["success"] and not infos[1]["success"], (d0.origin, d0.predicted_success)
    assert infos[2]["success"] and d1.origin in ("library", "refine") and d1.predicted_success >= 0.5, d1


def test_a_task_on_another_machine_proposes_from_the_drivers_library(tmp_path):
    """`--ray` / `--workers`: the library's bytes travel with each task (a node has none of the
    driver's files), so a task proposes its member even after the driver's file is gone."""
    from workbench.search_eval import batch_task

    lib = Library(np.zeros((1, 4)), np.full((1, 7), 0.25), "arm").save(tmp_path / "lib.npz")
    data = search_library.travelling(str(lib), "arm")
    lib.unlink()
    assert search_library.travelling("none", "arm") is None
    small = SearchConfig(**{**SMALL.__dict__, "screen_twins": 1})
    policy = DEFAULT_POLICY_PATH.read_bytes()
    args = (policy, DEFAULT_POLICY_PATH.name, "rand", 4, 7, 0, "arm", 0.01, small, 4)
    runs = [batch_task(*args, library) for library in (None, data)]
    searched = [k for k, line in enumerate(runs[0]["log"]) if "explore" in line["stages"]]
    assert searched, "a scene past the screen"
    for k in searched:  # the same search, and one candidate more: the library's member
        assert runs[1]["log"][k]["candidates"] == runs[0]["log"][k]["candidates"] + 1


def test_shipped_means_the_policys_own_library_first(tmp_path, monkeypatch):
    monkeypatch.setattr(search_library, "SHIPPED_DIR", tmp_path)
    name = "arm_theta-fix_flex-true_seed-0.pt"
    assert search_library.resolve("shipped", "arm", name) is None  # none ships: no library
    Library(np.zeros((2, 4)), np.zeros((2, 7)), "arm").save(tmp_path / "arm.npz")
    assert len(search_library.resolve("shipped", "arm", name)) == 2  # the layout's
    Library(np.zeros((3, 4)), np.zeros((3, 7)), "arm").save(tmp_path / "arm_theta-fix_flex-true_seed-0.npz")
    assert len(search_library.resolve("shipped", "arm", name)) == 3  # the policy's own
    assert len(search_library.resolve("shipped", "arm", "arm_theta-rand_flex-true_seed-0.pt")) == 2
    assert search_library.resolve("none", "arm", name) is None
    assert load_policy(DEFAULT_POLICY_PATH).source_name == DEFAULT_POLICY_PATH.name


def test_every_shipped_library_loads_and_belongs_to_a_shipped_policy():
    """A library ships only beside the policy whose search built it (README, session 15): each file
    under static/models/search_library loads for its layout, holds primitives, and is named after a
    shipped policy file."""
    policies = DEFAULT_POLICY_PATH.parent
    shipped = sorted(search_library.SHIPPED_DIR.glob("*.npz"))
    assert shipped, "no library ships"
    for path in shipped:
        layout = path.stem.split("_", 1)[0]
        library = search_library.load(path, layout)
        assert len(library) >= 100, path
        assert (policies / f"{path.stem}.pt").is_file(), f"{path.name}: no policy of that name ships"
        assert search_library.resolve("shipped", layout, f"{path.stem}.pt") is not None
