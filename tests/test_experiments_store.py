"""experiments.store: resumption, damaged and foreign files, grid changes, unusable directories.

Records here are made by hand from the grid's tasks (no environment runs)."""

import json

import pytest

from experiments.grid import Grid
from experiments.store import EpisodeStore, Staging, StoreError, check_writable

GRID = Grid(name="t", policy="scripted", trackers=("oracle",), ee_noise=((0.0, 0.0),),
            keypoint_noise_px=(1.0,), trials=3, seed=5, n_particles=None)


def _record(task):
    return {**task, "success": task["trial"] != 1, "failure_reason": None, "steps": 10,
            "seconds": 0.1, "ms_per_step": 10.0, "scene": {}}


def _store(out, grid=GRID, n=3):
    logs = []
    store = EpisodeStore(out, grid, log=logs.append)
    for task in grid.tasks()[:n]:
        store.append(_record(task))
    return store, logs


def _reopen(out, grid=GRID):
    logs = []
    return EpisodeStore(out, grid, log=logs.append), logs


def test_resume_reads_every_episode_back(tmp_path):
    _store(tmp_path)
    store, logs = _reopen(tmp_path)
    assert sorted(k[-1] for k in store.records) == [0, 1, 2] and logs == []
    store.append(_record(GRID.tasks()[0]))  # already stored: ignored
    assert (tmp_path / "episodes.jsonl").read_text().count("\n") == 3


def test_blank_lines_are_skipped(tmp_path):
    _store(tmp_path)
    path = tmp_path / "episodes.jsonl"
    lines = path.read_text().splitlines()
    path.write_text(lines[0] + "\n\n" + lines[1] + "\n  \n" + lines[2] + "\n\n")
    store, logs = _reopen(tmp_path)
    assert len(store.records) == 3 and logs == []


@pytest.mark.parametrize("newline", [False, True], ids=["cut", "cut_with_newline"])
def test_interrupted_last_line_is_set_aside(tmp_path, newline):
    _store(tmp_path)
    path = tmp_path / "episodes.jsonl"
    text = path.read_text()
    last = text.splitlines()[-1]
    cut = text[: len(text) - len(last) // 2 - 1] + ("\n" if newline else "")
    path.write_text(cut)
    store, logs = _reopen(tmp_path)
    assert sorted(k[-1] for k in store.records) == [0, 1]
    assert len(logs) == 1 and "incomplete or corrupt" in logs[0]
    assert (tmp_path / "episodes.jsonl.corrupt").read_text().startswith(last[: len(last) // 2])
    assert path.read_text() == "\n".join(text.splitlines()[:2]) + "\n"
    store.append(_record(GRID.tasks()[2]))
    assert len(_reopen(tmp_path)[0].records) == 3


def test_corrupt_middle_line_is_refused_and_kept(tmp_path):
    _store(tmp_path)
    path = tmp_path / "episodes.jsonl"
    lines = path.read_text().splitlines()
    lines[1] = lines[1][:20]
    text = "\n".join(lines) + "\n"
    path.write_text(text)
    with pytest.raises(StoreError, match="line 2 .* corrupt"):
        _reopen(tmp_path)
    assert path.read_text() == text


def test_an_episode_outside_the_grid_is_refused(tmp_path):
    _store(tmp_path, n=2)
    path = tmp_path / "episodes.jsonl"
    stray = _record({**GRID.tasks()[0], "trial": 99, "seed": 104})
    with open(path, "a") as fh:
        fh.write(json.dumps(stray) + "\n")
    text = path.read_text()
    with pytest.raises(StoreError, match=r"line 3 .*\('oracle', 0.0, 0.0, 1.0, 99\).*not part"):
        _reopen(tmp_path)
    assert path.read_text() == text  # nothing lost, nothing counted


def test_an_episode_that_disagrees_with_the_grid_is_refused(tmp_path):
    _store(tmp_path, n=2)
    with open(tmp_path / "episodes.jsonl", "a") as fh:
        fh.write(json.dumps(_record({**GRID.tasks()[2], "seed": 0})) + "\n")
    with pytest.raises(StoreError, match=r"line 3 .*disagrees.*\['seed'\]"):
        _reopen(tmp_path)


def test_duplicate_episode_is_refused(tmp_path):
    _store(tmp_path)
    path = tmp_path / "episodes.jsonl"
    first = path.read_text().splitlines()[0]
    path.write_text(path.read_text() + first + "\n")
    with pytest.raises(StoreError, match="line 4 .* duplicates"):
        _reopen(tmp_path)


def test_another_grid_is_refused(tmp_path):
    _store(tmp_path)
    with pytest.raises(StoreError, match=r"another grid.*'trials': \(3, 4\)"):
        _reopen(tmp_path, GRID.replace(trials=4))
    assert len(_reopen(tmp_path)[0].records) == 3


def test_unreadable_grid_json_is_a_clear_error(tmp_path):
    (tmp_path / "grid.json").write_text('{"trials": 3,')
    with pytest.raises(StoreError, match="grid.json is not a readable grid"):
        _reopen(tmp_path)
    (tmp_path / "grid.json").write_text('{"trials": 3, "colour": "red"}')
    with pytest.raises(StoreError, match="grid.json.*colour"):
        _reopen(tmp_path)


def test_grid_json_of_an_older_version_resumes(tmp_path):
    # written before needle_radius_mm existed: that run used the default radius
    spec = GRID.to_dict()
    del spec["needle_radius_mm"]
    (tmp_path / "grid.json").write_text(json.dumps(spec))
    _reopen(tmp_path)
    with pytest.raises(StoreError, match="needle_radius_mm"):
        _reopen(tmp_path, GRID.replace(needle_radius_mm=7.0))


def test_check_writable(tmp_path):
    check_writable(tmp_path / "a" / "b")
    assert not (tmp_path / "a").exists() and list(tmp_path.iterdir()) == []
    (tmp_path / "f").write_text("x")
    with pytest.raises(StoreError, match="not a directory"):
        check_writable(tmp_path / "f")
    with pytest.raises(StoreError, match="not a directory"):
        check_writable(tmp_path / "f" / "sub")
    with pytest.raises(StoreError, match="cannot create"):
        EpisodeStore(tmp_path / "f" / "sub", GRID)


# ------------------------------------------------------------------ the inputs' fingerprints
def _tracker_config(tmp_path, name="mine.yaml"):
    path = tmp_path / name
    path.write_text("method: cpfrp\nn_particles: 100\n")
    return path


def _grid_with(config, policy="scripted"):
    return Grid(name="t", policy=policy, trackers=(str(config),), ee_noise=((0.0, 0.0),),
                keypoint_noise_px=(1.0,), trials=2, seed=5, n_particles=None, oracle_row=False)


def test_the_inputs_are_recorded_by_their_sha256(tmp_path):
    import hashlib

    config = _tracker_config(tmp_path)
    _store(tmp_path / "out", _grid_with(config), n=1)
    recorded = json.loads((tmp_path / "out" / "inputs.json").read_text())
    assert recorded == {f"tracker {config}": hashlib.sha256(config.read_bytes()).hexdigest()}
    store, logs = _reopen(tmp_path / "out", _grid_with(config))   # unchanged: resumes
    assert len(store.records) == 1 and logs == []


def test_an_edited_tracker_config_is_refused_not_resumed(tmp_path):
    config = _tracker_config(tmp_path)
    out = tmp_path / "out"
    _store(out, _grid_with(config), n=1)
    before = (out / "episodes.jsonl").read_bytes()
    config.write_text("method: cpfrp\nn_particles: 200\n")     # the same name, another tracker
    with pytest.raises(StoreError, match=rf"{config}.*has changed since.*new --out"):
        _reopen(out, _grid_with(config))
    config.unlink()
    with pytest.raises(StoreError, match="cannot be read now"):
        _reopen(out, _grid_with(config))
    assert (out / "episodes.jsonl").read_bytes() == before     # nothing touched


def test_an_edited_checkpoint_is_refused(tmp_path):
    from policies.learned import DEFAULT_CHECKPOINT

    ckpt = tmp_path / "model.zip"
    ckpt.write_bytes(DEFAULT_CHECKPOINT.read_bytes())
    grid = Grid(name="t", policy=str(ckpt), trackers=("oracle",), ee_noise=((0.0, 0.0),),
                keypoint_noise_px=(1.0,), trials=2, seed=5, n_particles=None)
    _store(tmp_path / "out", grid, n=1)
    ckpt.write_bytes(ckpt.read_bytes() + b"\0")                 # retrained in place, say
    with pytest.raises(StoreError, match=r"policy .*model.zip.*has changed"):
        _reopen(tmp_path / "out", grid)


def test_a_run_from_before_inputs_json_gets_one_with_a_warning(tmp_path):
    config = _tracker_config(tmp_path)
    out = tmp_path / "out"
    _store(out, _grid_with(config), n=1)
    (out / "inputs.json").unlink()
    store, logs = _reopen(out, _grid_with(config))
    assert len(store.records) == 1 and (out / "inputs.json").exists()
    assert len(logs) == 1 and "were not recorded" in logs[0]


def test_a_scripted_grid_of_named_trackers_has_no_inputs(tmp_path):
    _store(tmp_path, n=1)
    assert json.loads((tmp_path / "inputs.json").read_text()) == {}


def test_reading_finished_results_ignores_the_inputs(tmp_path):
    from experiments.compare import load_run

    config = _tracker_config(tmp_path)
    out = tmp_path / "out"
    _store(out, _grid_with(config), n=2)
    config.write_text("method: cpfrp\nn_particles: 300\n")
    _, runs = load_run(out)                                     # a comparison reads them still
    assert len(runs) == 2


# ------------------------------------------------------------- read only (a reader's store)
def _cut_last_line(path):
    text = path.read_text()
    cut = text[: len(text) - len(text.splitlines()[-1]) // 2 - 1]
    path.write_text(cut)
    return cut.encode()


def test_read_only_skips_a_torn_last_line_and_leaves_the_file_as_it_is(tmp_path):
    _store(tmp_path)
    path = tmp_path / "episodes.jsonl"
    before = _cut_last_line(path)
    logs = []
    store = EpisodeStore(tmp_path, GRID, log=logs.append, check_inputs=False, read_only=True)
    assert sorted(k[-1] for k in store.records) == [0, 1]
    assert path.read_bytes() == before and not (tmp_path / "episodes.jsonl.corrupt").exists()
    assert len(logs) == 1 and str(path) in logs[0] and "left in the file as it is" in logs[0]
    with pytest.raises(StoreError, match="read-only"):
        store.append(_record(GRID.tasks()[2]))
    assert path.read_bytes() == before
    store, logs = _reopen(tmp_path)          # a writing store still sets the line aside
    assert len(store.records) == 2 and "set aside" in logs[0]
    assert (tmp_path / "episodes.jsonl.corrupt").exists()


def test_read_only_creates_and_records_nothing(tmp_path):
    with pytest.raises(StoreError, match="not a run directory"):
        EpisodeStore(tmp_path / "none", GRID, read_only=True)
    assert not (tmp_path / "none").exists()
    config = _tracker_config(tmp_path)
    out = tmp_path / "out"
    _store(out, _grid_with(config), n=1)
    (out / "inputs.json").unlink()
    names = sorted(p.name for p in out.iterdir())
    store = EpisodeStore(out, _grid_with(config), read_only=True)   # inputs checked, not written
    assert len(store.records) == 1 and sorted(p.name for p in out.iterdir()) == names


# ----------------------------------------------------------------- outputs all or nothing
def test_staging_moves_every_output_into_place_together(tmp_path):
    out = tmp_path / "new" / "out"
    with Staging() as stage:
        a, b = stage.file(out / "a.csv"), stage.file(out / "b.png")
        assert a.parent == out and a.suffix == ".csv" and b.suffix == ".png"
        a.write_text("a")
        b.write_text("b")
        assert not (out / "a.csv").exists()             # nothing in place before the end
    assert sorted(p.name for p in out.iterdir()) == ["a.csv", "b.png"]
    assert (out / "a.csv").read_text() == "a"


@pytest.mark.parametrize("error", [KeyboardInterrupt, OSError])
def test_staging_stopped_halfway_leaves_nothing_and_the_earlier_outputs(tmp_path, error):
    out = tmp_path / "out"
    out.mkdir()
    (out / "a.csv").write_text("earlier")
    with pytest.raises(error):
        with Staging() as stage:
            stage.file(out / "a.csv").write_text("half")
            stage.file(tmp_path / "made" / "b.png").write_text("half")
            raise error()
    assert [p.name for p in out.iterdir()] == ["a.csv"] and (out / "a.csv").read_text() == \
        "earlier"
    assert sorted(p.name for p in tmp_path.iterdir()) == ["out"]    # "made" removed again


def test_staging_a_directory_replaces_only_the_earlier_runs_files(tmp_path):
    out = tmp_path / "frames"
    with Staging() as stage:
        d = stage.directory(out, lambda name: name.startswith("f"))
        for n in ("f1", "f2", "f3"):
            (d / n).write_text("old")
    (out / "notes.txt").write_text("mine")
    with Staging() as stage:
        (stage.directory(out, lambda name: name.startswith("f")) / "f1").write_text("new")
    assert sorted(p.name for p in out.iterdir()) == ["f1", "notes.txt"]
    assert (out / "f1").read_text() == "new" and sorted(p.name for p in tmp_path.iterdir()) == [
        "frames"]


def test_a_config_path_in_capitals_is_a_config_and_fingerprinted(tmp_path):
    from experiments.store import input_files

    config = _tracker_config(tmp_path, "Mine.YAML")
    grid = _grid_with(config)
    assert grid.tasks()[0]["tracker"] == "Mine"
    assert input_files(grid) == {f"tracker {config}": config}
