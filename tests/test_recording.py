"""Rerun recordings: read the .rrd back headless and compare it with the env's own trajectory."""

from __future__ import annotations

import os
import subprocess
import sys
from collections import defaultdict
from pathlib import Path

import numpy as np
import pytest
import typer
from typer.testing import CliRunner

from hwattack import evaluation, game, recording
from hwattack.cli import record as cli_record
from hwattack.config import ScenarioConfig
from hwattack.game import SENSORS
from hwattack.players import make_player

rr = pytest.importorskip("rerun")

SCENARIO = ScenarioConfig(duration=3.0)  # 30 steps
DEFENDER, ATTACKER, SEED, FRAME_EVERY = "kalman", "switching", 4321, 5
STATE = ["spacing/actual", "spacing/optimal", "spacing/believed", "deviation", "regret", "speed/leader", "speed/follower"]
MOVES = ["speed/estimated"] + [f"{g}/{s}" for g in ("readings", "attack", "weights") for s in SENSORS]
ROAD = ["road/leader", "road/follower", "road/target", "road/believed_leader"]


def factories(defender=DEFENDER, attacker=ATTACKER):
    return (lambda: make_player(defender, "defender")), (lambda: make_player(attacker, "attacker"))


def env_trajectory(scenario, defender, attacker, seed):
    """The env's own infos, step 0 (reset) .. N, from the evaluation loop without any recorder."""
    env = evaluation.make_eval_env(scenario)
    env.set_opponents([lambda: make_player(attacker, "attacker")])
    _, info = env.reset(seed=seed)
    player = make_player(defender, "defender")
    player.reset(env)
    infos, done = [info], False
    while not done:
        _, _, terminated, truncated, info = env.step(player.act(env))
        infos.append(info)
        done = terminated or truncated
    env.close()
    return infos


def read_rrd(path, dt=0.1):
    """entity -> {"static": {component: value}, "rows": {step: [row, ...]}, "frames": {step: ndarray}};
    the step of a row is its sim_time / ``dt`` (the scenario's step)."""
    import pyarrow as pa

    reader = rr.chunk.RrdReader(path)
    out = defaultdict(lambda: {"static": {}, "rows": defaultdict(list), "frames": {}})
    for chunk in reader.stream().to_chunks():
        entity = chunk.entity_path.lstrip("/")
        rb = chunk.to_record_batch()
        names = [n for n in rb.schema.names if n not in ("rerun.controls.RowId", recording.TIMELINE)]
        if chunk.is_static:
            for n in names:
                out[entity]["static"][n] = rb.column(n).to_pylist()[-1]
            continue
        steps = [round(ns * 1e-9 / dt) for ns in rb.column(recording.TIMELINE).cast(pa.int64()).to_pylist()]
        if "Image:buffer" in names:
            formats = rb.column("Image:format").to_pylist()
            buffers = rb.column("Image:buffer")
            for i, k in enumerate(steps):
                f = formats[i][0]
                pixels = np.asarray(buffers[i].values.flatten(), dtype=np.uint8)
                out[entity]["frames"][k] = pixels.reshape(f["height"], f["width"], -1)
            continue
        cols = {n: rb.column(n).to_pylist() for n in names}
        for i, k in enumerate(steps):
            out[entity]["rows"][k].append({n: cols[n][i] for n in names})
    return out


def scalar(data, entity, step):
    rows = data[entity]["rows"][step]
    assert len(rows) == 1, (entity, step, rows)
    return rows[0]["Scalars:scalars"][0]


def series(data, entity):
    rows = data[entity]["rows"]
    return {k: v[0]["Scalars:scalars"][0] for k, v in sorted(rows.items())}


@pytest.fixture(scope="module")
def recorded(tmp_path_factory):
    path = tmp_path_factory.mktemp("rec") / "tiny.rrd"
    d, a = factories()
    summary = recording.record_episodes(path, SCENARIO, d, a, episodes=1, seed=SEED, frame_every=FRAME_EVERY, round_label="round 1")
    return summary, read_rrd(path), env_trajectory(SCENARIO, DEFENDER, ATTACKER, SEED)


def test_entities_and_row_counts(recorded):
    summary, data, infos = recorded
    n = len(infos) - 1
    assert n == SCENARIO.steps == summary.steps == 30
    p = "episode_0"
    for e in STATE:
        assert sorted(data[f"{p}/plots/{e}"]["rows"]) == list(range(n + 1)), e
        assert "SeriesLines:colors" in data[f"{p}/plots/{e}"]["static"], e
    for e in MOVES:
        assert sorted(data[f"{p}/plots/{e}"]["rows"]) == list(range(1, n + 1)), e
    for e in ROAD:
        assert sorted(data[f"{p}/{e}"]["rows"]) == list(range(n + 1)), e
        assert data[f"{p}/{e}"]["static"]["Boxes2D:half_sizes"] == [[2.5, 1.0]]
    expected_frames = sorted(set(range(0, n + 1, FRAME_EVERY)) | {n})
    assert sorted(data[f"{p}/frame"]["frames"]) == expected_frames == summary.traces[0].frame_steps
    assert summary.frames == len(expected_frames)
    # Sensor colours are consistent across readings, attack and weights, and distinct per sensor.
    colours = {s: data[f"{p}/plots/readings/{s}"]["static"]["SeriesLines:colors"] for s in SENSORS}
    assert len({str(c) for c in colours.values()}) == len(SENSORS)
    for g in ("attack", "weights"):
        for s in SENSORS:
            assert data[f"{p}/plots/{g}/{s}"]["static"]["SeriesLines:colors"] == colours[s]
    # One timeline, in seconds since the reset; no wall clock, no step numbers.
    reader = rr.chunk.RrdReader(summary.path)
    chunks = [c for c in reader.stream().to_chunks() if not c.is_static]
    assert {t for c in chunks for t in c.timeline_names} == {"sim_time"}
    assert {str(c.to_record_batch().schema.field("sim_time").type) for c in chunks} == {"duration[ns]"}
    # Without the spacing feedback the defender's own weights are the fused ones: no series of their own.
    assert not any(e.startswith(f"{p}/plots/policy_weights") for e in data)


def test_logged_values_equal_the_env_trajectory(recorded):
    summary, data, infos = recorded
    p = "episode_0/plots"
    for k, info in enumerate(infos):
        assert scalar(data, f"{p}/deviation", k) == pytest.approx(info["deviation"], abs=1e-12)
        assert scalar(data, f"{p}/spacing/actual", k) == pytest.approx(info["spacing"], abs=1e-12)
        assert scalar(data, f"{p}/spacing/optimal", k) == pytest.approx(info["optimal_spacing"], abs=1e-12)
        assert scalar(data, f"{p}/speed/leader", k) == pytest.approx(info["leader_speed"], abs=1e-12)
        if k == 0:
            continue
        assert scalar(data, f"{p}/speed/estimated", k) == pytest.approx(info["estimated_speed"], abs=1e-12)
        for j, s in enumerate(SENSORS):
            assert scalar(data, f"{p}/readings/{s}", k) == pytest.approx(info["readings"][j], abs=1e-12)
            assert scalar(data, f"{p}/attack/{s}", k) == pytest.approx(info["attack"][j], abs=1e-12)
            assert scalar(data, f"{p}/weights/{s}", k) == pytest.approx(info["weights"][j], abs=1e-12)
    # The switching attacker really attacks something, so the comparison above is not all zeros.
    assert any(abs(v) > 0 for s in SENSORS for v in series(data, f"{p}/attack/{s}").values())
    # Road view: leader rear at the spacing, target (ghost follower) front at the deviation.
    k = len(infos) - 1
    leader = data["episode_0/road/leader"]["rows"][k][0]["Boxes2D:centers"][0]
    target = data["episode_0/road/target"]["rows"][k][0]["Boxes2D:centers"][0]
    assert leader[0] == pytest.approx(infos[k]["spacing"] + 2.5, abs=1e-4)
    assert target[0] == pytest.approx(infos[k]["deviation"] - 2.5, abs=1e-4)
    # Believed spacing: dead reckoning with the estimated leader speed.
    believed = infos[0]["spacing"] + sum(
        SCENARIO.dt * (infos[i]["estimated_speed"] - infos[i]["follower_speed"]) for i in range(1, k + 1)
    )
    assert scalar(data, f"{p}/spacing/believed", k) == pytest.approx(believed, abs=1e-9)


def test_the_recorded_episode_is_the_evaluated_one(recorded):
    summary, _, _ = recorded
    d, a = factories()
    expected = evaluation.run_episode(evaluation.make_eval_env(SCENARIO), d(), a, SEED)
    assert summary.results == [expected]


def test_frames_are_real_pictures(recorded):
    _, data, _ = recorded
    frames = data["episode_0/frame"]["frames"]
    for k, img in frames.items():
        assert img.shape == (200, 800, 3), k
        assert img.std() > 5.0, k  # a blank (dummy-driver) frame has std 0


def test_blueprint_and_events(recorded):
    summary, data, _ = recorded
    reader = rr.chunk.RrdReader(summary.path)
    [rec] = reader.recordings()
    assert rec.recording_id == summary.recording_id and rec.application_id == "hwattack"
    assert len(reader.blueprints()) == 1
    origins = set()
    for chunk in reader.stream(store=reader.blueprints()[0]).to_chunks():
        rb = chunk.to_record_batch()
        if "ViewBlueprint:space_origin" in rb.schema.names:
            origins.update(v[0] for v in rb.column("ViewBlueprint:space_origin").to_pylist() if v)
    assert {"episode_0/frame", "episode_0/road", "episode_0/plots/deviation", "events"} <= origins
    texts = [r["TextLog:text"][0] for rows in data["events"]["rows"].values() for r in rows]
    assert any("start [round 1]" in t and f"defender {DEFENDER} vs attacker {ATTACKER}" in t for t in texts), texts
    assert any(" end [round 1]" in t and "no collision" in t for t in texts), texts


def read_blueprint(path):
    """The saved default blueprint: {"views": {view id: {"class", "name", "origin", "legend_corner",
    "legend_visible", "time_range": (start, end) [ns], "y_range"}}, "time_panel": {"timeline", "state"}}."""
    reader = rr.chunk.RrdReader(path)
    [store] = reader.blueprints()
    views, panel = defaultdict(dict), {}

    def one(rb, column):
        return rb.column(column).to_pylist()[-1][0] if column in rb.schema.names else None

    for chunk in reader.stream(store=store).to_chunks():
        rb, parts = chunk.to_record_batch(), chunk.entity_path.strip("/").split("/")
        if parts[0] == "time_panel":
            panel = {"timeline": one(rb, "TimePanelBlueprint:timeline"), "state": one(rb, "TimePanelBlueprint:state")}
        if parts[0] != "view":
            continue
        view = views[parts[1]]
        if len(parts) == 2:
            view.update({"class": one(rb, "ViewBlueprint:class_identifier"), "name": one(rb, "ViewBlueprint:display_name"),
                         "origin": one(rb, "ViewBlueprint:space_origin")})
        elif parts[2] == "PlotLegend":
            view.update({"legend_corner": one(rb, "PlotLegend:corner"), "legend_visible": one(rb, "PlotLegend:visible")})
        elif parts[2] == "TimeAxis":
            r = one(rb, "TimeAxis:view_range")
            view["time_range"] = (r["start"], r["end"])
        elif parts[2] == "ScalarAxis":
            view["y_range"] = tuple(one(rb, "ScalarAxis:range"))
    return {"views": dict(views), "time_panel": panel}


def rgb(packed):
    """A colour as logged (0xRRGGBBAA) -> (r, g, b)."""
    return (packed >> 24) & 255, (packed >> 16) & 255, (packed >> 8) & 255


RIGHT_TOP = rr.blueprint.Corner2D.RightTop.value


def check_plots(path, data, plots, prefix="episode_0"):
    """Every plot of ``plots`` (recording.follow_plots / platoon_plots) is in the blueprint; its
    legend lists the series' logged names: none for one series (the title names it), else in the
    right top corner, past the data, in the share of the plot a box of its longest name takes."""
    bp = read_blueprint(path)
    assert bp["time_panel"]["timeline"] == recording.TIMELINE == "sim_time"  # the axes count seconds
    series = {v["origin"]: v for v in bp["views"].values() if v["class"] == "TimeSeries"}
    assert sorted(series) == sorted(f"{prefix}/plots/{group}" for group, _, _ in plots)
    last = max(max(d["rows"]) for e, d in data.items() if e.startswith(f"{prefix}/plots/") and d["rows"]) * SCENARIO.dt
    ends = set()
    for group, title, labels in plots:
        view = series[f"{prefix}/plots/{group}"]
        assert view["name"] == title
        origin = view["origin"]
        logged = [d["static"]["SeriesLines:names"][0] for e, d in data.items()
                  if (e == origin or e.startswith(origin + "/")) and "SeriesLines:names" in d["static"]]
        if group == "readings":
            logged.append(data[f"{prefix}/plots/speed/leader"]["static"]["SeriesLines:names"][0])
        assert sorted(logged) == sorted(labels), group
        start, end = view["time_range"]
        assert start == 0
        ends.add(end)
        if len(labels) == 1:
            assert view["legend_visible"] is False, group
            continue
        assert view["legend_visible"] in (None, True) and view["legend_corner"] == RIGHT_TOP, group
        box = recording.LEGEND_BASE_PX + recording.LEGEND_CHAR_PX * max(len(label) for label in labels)
        free = (end * 1e-9 - last) / (end * 1e-9) * recording.PLOT_WIDTH_PX  # [px] right of the last sample
        assert free >= box, (group, free, box)
    assert len(ends) == 1  # one time axis: the cursor is at the same place in every plot


def test_blueprint_legends_past_the_data_and_seconds_on_the_time_axis(recorded):
    summary, data, _ = recorded
    check_plots(summary.path, data, recording.follow_plots(SCENARIO))
    plots = {g: labels for g, _, labels in recording.follow_plots(SCENARIO)}
    assert len(plots["deviation"]) == len(plots["regret"]) == 1 and len(plots["readings"]) == 5
    names = [v["name"] for v in read_blueprint(summary.path)["views"].values()]
    # the spacing feedback is off: no panel for the defender's own weights
    assert "policy_weights" not in plots and not any("own weights" in n for n in names if n)
    assert "weights" in names


def test_road_labels_never_lie_on_a_box(recorded):
    """The viewer writes a box's label under it (+y), up to ROAD_LABEL_HEIGHT tall and a little wider
    than the box: at no step does that strip meet another box."""
    _, data, _ = recorded
    half_l, half_w = recording.CAR_LENGTH / 2, recording.CAR_WIDTH / 2
    boxes = {e: {k: rows[0]["Boxes2D:centers"][0] for k, rows in data[f"episode_0/{e}"]["rows"].items()} for e in ROAD}
    steps = sorted(boxes["road/follower"])
    assert steps == list(range(SCENARIO.steps + 1))
    for k in steps:
        for a in ROAD:
            (ax, ay) = boxes[a][k]
            label = (ax - half_l - 1.0, ax + half_l + 1.0, ay + half_w, ay + half_w + recording.ROAD_LABEL_HEIGHT)
            for b in ROAD:
                if b == a:
                    continue
                (bx, by) = boxes[b][k]
                overlap_x = min(label[1], bx + half_l) - max(label[0], bx - half_l)
                overlap_y = min(label[3], by + half_w) - max(label[2], by - half_w)
                assert overlap_x <= 0 or overlap_y <= 0, (k, a, b)
    # and the ghosts do ride their own rows (a label strip under a car would meet them otherwise)
    assert {round(c[1], 6) for e in ROAD for c in boxes[e].values()} == {-recording.ROAD_ROW, 0.0, recording.ROAD_ROW}


def test_platoon_followers_have_a_colour_each_in_plots_road_and_picture(tmp_path):
    from hwattack.envs.follow import FOLLOWER_COLOR, LEADER_COLOR
    from hwattack.players import spec_factory

    scenario = ScenarioConfig(duration=1.0, platoon={"followers": 4, "attacked": [2]})
    summary = recording.record_episodes(tmp_path / "p.rrd", scenario, spec_factory("median", "defender"),
                                        spec_factory("constant:beacon", "attacker"), 1, 3, frame_every=5)
    data = read_rrd(summary.path)
    colors = [rgb(data[f"episode_0/plots/deviation/follower_{k}"]["static"]["SeriesLines:colors"][0]) for k in range(1, 5)]
    assert colors[1] == recording.ATTACKED_MARK and len(set(colors)) == 4
    marks = [LEADER_COLOR, recording.ATTACKED_MARK, recording.CRASH_COLOR[:3]]
    for i, c in enumerate(colors):
        if i != 1:  # apart from the leader's, the attacked and the crash colours, and from one another
            assert min(np.linalg.norm(np.subtract(c, m)) for m in marks) >= 90, c
            assert min(np.linalg.norm(np.subtract(c, o)) for o in colors[:i] + colors[i + 1:]) >= 70, c
        for group in ("speed", "regret", "estimation_error"):
            assert rgb(data[f"episode_0/plots/{group}/follower_{i + 1}"]["static"]["SeriesLines:colors"][0]) == c
        assert rgb(data[f"episode_0/road/follower_{i + 1}"]["rows"][0][0]["Boxes2D:colors"][0]) == c
    # the highway-env picture: each follower in its own colour, none in the pair's follower green
    picture = data["episode_0/frame"]["frames"][0]
    for c in colors:
        assert np.all(picture == c, axis=-1).sum() > 50, c
    assert not np.all(picture == FOLLOWER_COLOR, axis=-1).any()
    check_plots(summary.path, data, recording.platoon_plots(scenario))
    # eight followers, one attacked: eight colours, seven of the palette
    assert len(set(recording.platoon_colors(8, {0}))) == 8 and recording.platoon_colors(8, {0})[0] == recording.ATTACKED_MARK


def test_rrd_verify_and_atomic_write(recorded):
    summary, _, _ = recorded
    exe = Path(sys.executable).parent / "rerun"
    if not exe.is_file():
        pytest.skip("no rerun executable next to the interpreter")
    proc = subprocess.run([str(exe), "rrd", "verify", str(summary.path)], capture_output=True, text=True, timeout=60)
    assert proc.returncode == 0, proc.stderr
    assert [p.name for p in summary.path.parent.iterdir()] == [summary.path.name]  # no temporary left


def test_same_seed_same_content_other_seed_differs(recorded, tmp_path):
    summary, data, _ = recorded
    d, a = factories()
    again = recording.record_episodes(tmp_path / "again.rrd", SCENARIO, d, a, 1, SEED, frame_every=0, round_label="round 1")
    other = recording.record_episodes(tmp_path / "other.rrd", SCENARIO, d, a, 1, SEED + 1, frame_every=0, round_label="round 1")
    assert again.recording_id == summary.recording_id != other.recording_id
    again_data, other_data = read_rrd(again.path), read_rrd(other.path)
    for e in STATE + MOVES:
        assert series(again_data, f"episode_0/plots/{e}") == series(data, f"episode_0/plots/{e}"), e
    assert series(other_data, "episode_0/plots/deviation") != series(data, "episode_0/plots/deviation")
    assert not again_data["episode_0/frame"]["frames"]  # frame_every=0: no pictures


def test_collision_and_several_episodes(tmp_path):
    # A short headway and a full bias on every sensor: the follower closes in and hits the leader.
    scenario = ScenarioConfig(duration=12.0, spacing={"standstill": 1.0, "headway": 0.1})
    d, a = factories("equal", "constant")
    summary = recording.record_episodes(tmp_path / "crash.rrd", scenario, d, a, episodes=2, seed=7, frame_every=0)
    data = read_rrd(summary.path)
    for i in range(2):
        infos = env_trajectory(scenario, "equal", "constant", 7 + i)
        crash = next(k for k, info in enumerate(infos) if info["crashed"])
        assert summary.traces[i].collision_step == crash
        assert sorted(data[f"episode_{i}/plots/deviation"]["rows"]) == list(range(crash + 1))
        assert series(data, f"episode_{i}/plots/deviation")[crash] == pytest.approx(infos[crash]["deviation"], abs=1e-12)
        texts = [r["TextLog:text"][0] for r in data["events"]["rows"][crash]]
        assert any(f"episode {i}: collision at step {crash}" in t for t in texts), texts
        crashed_colour = data[f"episode_{i}/road/leader"]["rows"][crash][0]["Boxes2D:colors"]
        assert crashed_colour != data[f"episode_{i}/road/leader"]["rows"][0][0]["Boxes2D:colors"]
    assert [r.seed for r in summary.results] == [7, 8] and all(r.collided for r in summary.results)


def test_dummy_video_driver_is_refused(tmp_path, monkeypatch):
    monkeypatch.setenv("SDL_VIDEODRIVER", "dummy")
    d, a = factories()
    with pytest.raises(ValueError, match="blank frames"):
        recording.record_episodes(tmp_path / "x.rrd", SCENARIO, d, a, 1, SEED)
    assert not list(tmp_path.iterdir())


def test_png_summary(recorded, tmp_path):
    from matplotlib.image import imread

    summary, _, _ = recorded
    png = recording.write_png_summary(tmp_path / "s.png", summary.traces[0])
    assert png.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    img = imread(png)
    assert img.shape[0] > 500 and img[..., :3].std() > 0.05


def test_with_the_spacing_feedback_the_own_weights_are_a_series_and_a_png_panel(tmp_path):
    """The fused weights carry the feedback's pick, the policy's own weights are logged beside them:
    for oracle_feedback, the oracle's weights themselves."""
    from matplotlib.image import imread

    scenario = ScenarioConfig(duration=3.0, spacing_feedback={"gain": 5.0})
    path = tmp_path / "feedback.rrd"
    d, a = factories("oracle_feedback", "constant:beacon")
    summary = recording.record_episodes(path, scenario, d, a, episodes=1, seed=SEED, frame_every=FRAME_EVERY)
    data, infos = read_rrd(path), env_trajectory(scenario, "oracle_feedback", "constant:beacon", SEED)
    p, oracle, differ = "episode_0/plots", game.oracle_weights(1 / np.square([0.3, 0.5, 0.1, 1.0]), np.array([0, 0, 1.0, 0])), 0
    for k, info in enumerate(infos[1:], start=1):
        own = [scalar(data, f"{p}/policy_weights/{s}", k) for s in SENSORS]
        fused = [scalar(data, f"{p}/weights/{s}", k) for s in SENSORS]
        np.testing.assert_allclose(own, oracle, atol=1e-12)
        np.testing.assert_allclose(fused, info["weights"], atol=1e-12)
        differ += not np.allclose(own, fused)
    assert differ > 10
    # the feedback is on: its own weights have a panel beside the fused ones
    plots = [g for g, _, _ in recording.follow_plots(scenario)]
    assert plots[-2:] == ["weights", "policy_weights"]
    check_plots(path, data, recording.follow_plots(scenario))
    small = imread(recording.write_png_summary(tmp_path / "plain.png", recorded_trace_without_feedback(tmp_path)))
    big = imread(recording.write_png_summary(tmp_path / "fb.png", summary.traces[0]))
    assert big.shape[0] > small.shape[0]  # the extra panel


def recorded_trace_without_feedback(tmp_path):
    d, a = factories()
    return recording.record_episodes(tmp_path / "plain.rrd", SCENARIO, d, a, episodes=1, seed=SEED).traces[0]


# ------------------------------------------------------------------ command line


def app():
    a = typer.Typer()
    cli_record.register(a)
    return a


def test_cli_record_baselines_with_png(tmp_path):
    out = tmp_path / "r" / "cli.rrd"
    args = ["record", "--defender", "median", "--attacker", "constant:beacon", "--set", "scenario.duration=2",
            "--seed", "5", "--frame-every", "7", "--out", str(out), "--png"]
    res = CliRunner().invoke(app(), args)
    assert res.exit_code == 0, res.output
    assert out.is_file() and out.with_suffix(".png").is_file()
    data = read_rrd(out)
    assert sorted(data["episode_0/plots/deviation"]["rows"]) == list(range(21))
    assert sorted(data["episode_0/frame"]["frames"]) == [0, 7, 14, 20]  # every 7 steps and the last one
    infos = env_trajectory(ScenarioConfig(duration=2.0), "median", "constant:beacon", 5)
    assert series(data, "episode_0/plots/deviation")[20] == pytest.approx(infos[20]["deviation"], abs=1e-12)


def test_cli_png_of_a_platoon_is_refused_before_recording(tmp_path, monkeypatch):
    def no_recording(*args, **kwargs):
        raise AssertionError("recorded before refusing --png")

    monkeypatch.setattr(recording, "record_episodes", no_recording)
    out = tmp_path / "p.rrd"
    res = CliRunner().invoke(app(), ["record", "--scenario", "platoon", "--defender", "median", "--attacker", "none",
                                     "--png", "--out", str(out)])
    assert res.exit_code == 2, res.output
    assert "--png draws one pair's episode" in res.output and res.output.strip().count("\n") == 0, res.output
    assert not list(tmp_path.iterdir())


@pytest.mark.parametrize(
    "args, needle",
    [
        (["record", "--defender", "kalmann", "--attacker", "none"], "unknown defender 'kalmann'"),
        (["record", "--defender", "kalman"], "give both --defender SPEC and --attacker SPEC"),
        (["record", "--defender", "kalman", "--attacker", "none", "--out", "x.txt"], "must end with .rrd"),
        (["record", "nowhere_run"], "does not exist"),
        (["view", "nowhere.rrd"], "does not exist"),
    ],
)
def test_cli_errors_are_one_line_exit_2(args, needle, tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)
    res = CliRunner().invoke(app(), args)
    assert res.exit_code == 2, res.output
    assert needle in res.output and res.output.strip().count("\n") == 0, res.output


def test_cli_record_run_folder(tmp_path):
    """A run folder with (untrained) PPO models: the run's scenario and both models are used."""
    import yaml

    from hwattack.config import TrainConfig
    from hwattack.training import build_model, make_role_env, save_model

    hp = {"n_steps": 8, "batch_size": 8}
    cfg = TrainConfig.model_validate(
        {"scenario": {"duration": 2.0}, "defender": {"algo": "ppo", "n_envs": 1, "hyperparams": hp},
         "attacker": {"algo": "ppo", "n_envs": 1, "hyperparams": hp}, "evaluation": {"seed": 77}}
    )
    run = tmp_path / "follow_1"
    run.mkdir()
    (run / "config.yaml").write_text(yaml.safe_dump(cfg.model_dump(mode="json")))
    for role in ("defender", "attacker"):
        model = build_model("ppo", hp, make_role_env(cfg, role, 1, 0), 0, None)
        save_model(cfg, role, model, run / f"{role}.pt")
    res = CliRunner().invoke(app(), ["record", str(run), "--frame-every", "0"])
    assert res.exit_code == 0, res.output
    assert "pickles" not in res.output  # model files of this package load without unpickling: no warning
    [rrd] = (run / "recordings").glob("*.rrd")
    assert rrd.name == "learned_vs_learned_seed77.rrd"
    data = read_rrd(rrd)
    texts = [r["TextLog:text"][0] for rows in data["events"]["rows"].values() for r in rows]
    assert any("defender learned vs attacker learned" in t and "[follow_1]" in t for t in texts), texts
    assert sorted(data["episode_0/plots/deviation"]["rows"]) == list(range(21))
    # `view` on the run folder picks this file (the newest one).
    older = run / "recordings" / "old.rrd"
    older.write_bytes(rrd.read_bytes())
    os.utime(older, (1_000_000_000, 1_000_000_000))
    assert recording.newest_rrd(run) == rrd


def test_view_plans_without_running_anything(tmp_path):
    a, b = tmp_path / "a.rrd", tmp_path / "sub" / "b.rrd"
    b.parent.mkdir()
    a.write_bytes(b"RRF2x")
    b.write_bytes(b"RRF2x")
    os.utime(a, (2_000_000_000, 2_000_000_000))
    os.utime(b, (1_000_000_000, 1_000_000_000))
    assert recording.newest_rrd(tmp_path) == a
    web = recording.plan_view(tmp_path, web=True, port=9123, grpc_port=9124, environ={})
    assert web.argv[1:] == ["--web-viewer", "--bind", "127.0.0.1", "--web-viewer-port", "9123", "--port", "9124", str(a)]
    assert web.url == "http://127.0.0.1:9123/?url=rerun%2Bhttp%3A%2F%2F127.0.0.1%3A9124%2Fproxy"
    native = recording.plan_view(b, web=False, environ={"DISPLAY": ":0"})
    assert native.argv[1:] == [str(b)]
    if sys.platform.startswith("linux"):
        headless = recording.plan_view(b, web=False, environ={})
        assert headless.argv is None and "--web" in headless.message and "no display" in headless.message
    (tmp_path / "empty").mkdir()
    with pytest.raises(ValueError, match="no .rrd file"):
        recording.newest_rrd(tmp_path / "empty")


def test_view_refuses_a_file_that_is_not_a_recording(tmp_path):
    from hwattack.recording import plan_view

    bad = tmp_path / "foreign.rrd"
    bad.write_text("not a recording")
    with pytest.raises(ValueError, match="is not a Rerun recording"):
        plan_view(bad, web=True)
