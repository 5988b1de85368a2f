"""Rerun recordings of seeded episodes, for visual review on a machine without a display.

One call of :func:`record_episodes` writes ONE ``.rrd`` file: every episode is played by
:func:`hwattack.evaluation.run_episode` itself (the recorder is its observer of every reset and
step), so a recording shows exactly the episodes that the evaluation table scores.

Entity layout (``docs/recording.md`` has the full table):

* ``episode_{i}/frame``: the highway-env picture, every ``frame_every`` steps and at the last step;
* ``episode_{i}/road/{leader,follower,target,believed_leader}``: a 2D road view in metres, in the
  follower's frame (its front bumper at x = 0, the road along +x);
* ``episode_{i}/plots/...``: time series (spacing, deviation, regret, speeds, and per sensor the
  readings, the injection and the defender's weights);
* ``events``: text events of every episode (start, collision, end), prefixed with the episode.

Each episode has its own prefix and its own clock, the ``sim_time`` timeline (seconds since its
reset), so the time cursor at t shows every episode at t and the blueprint has one tab per episode.
"""

from __future__ import annotations

import errno
import json
import os
import shutil
import subprocess
import sys
import time
import uuid
from dataclasses import dataclass, field
from pathlib import Path
from typing import Callable
from urllib.parse import quote

import numpy as np

from hwattack import evaluation, game
from hwattack.config import ScenarioConfig
from hwattack.envs.follow import FOLLOWER_COLOR, LEADER_COLOR
from hwattack.evaluation import EpisodeResult
from hwattack.players import Player
from hwattack.runs import atomic_savefig, atomic_target

SENSORS = game.SENSORS
#: One colour per sensor, the same in the viewer and in the PNG summary.
SENSOR_COLORS: dict[str, tuple[int, int, int]] = {
    "camera": (31, 119, 180),  # blue
    "radar": (148, 103, 189),  # purple
    "beacon": (214, 39, 40),  # red
    "roadside": (140, 86, 75),  # brown
}
ESTIMATE_COLOR = (23, 190, 207)  # cyan: the follower's estimate of the leader's speed
OPTIMAL_COLOR = (127, 127, 127)  # grey: the optimal safe spacing / the target position
BELIEVED_COLOR = (188, 189, 34, 200)  # olive, apart from the leader's orange: where the follower thinks the leader is
DEVIATION_COLOR = (0, 0, 0)
REGRET_COLOR = (227, 119, 194)
CAR_LENGTH = 5.0  # [m] highway_env.vehicle.kinematics.Vehicle.LENGTH
CAR_WIDTH = 2.0  # [m] Vehicle.WIDTH
LANE_WIDTH = 4.0  # [m] highway-env's default straight lane
CRASH_COLOR = (255, 40, 40, 255)
ROAD_COLORS = {
    "follower": FOLLOWER_COLOR,
    "leader": LEADER_COLOR,
    "target": OPTIMAL_COLOR,
    "believed_leader": BELIEVED_COLOR,
}
ROAD_LABELS = {"follower": "follower", "leader": "leader", "target": "target", "believed_leader": "believed leader"}
# [m] across the lane: the ghosts (the target and the believed leader) ride rows of their own, one
# each side of the cars' row. The viewer draws a box's label under the box: ROAD_LABEL_HEIGHT holds
# two lines of it at the road view's default zoom (measured in viewers 1280 and 1600 pixels wide), and
# rows ROAD_ROW apart leave that much free under every box, so no label lies on another row's box
# wherever the boxes are along the road.
ROAD_LABEL_HEIGHT = 4.0
ROAD_ROW = CAR_WIDTH + ROAD_LABEL_HEIGHT + 0.5
ROAD_OFFSETS = {"follower": 0.0, "leader": 0.0, "target": -ROAD_ROW, "believed_leader": ROAD_ROW}
SERIES_STYLES: dict[str, tuple[str, tuple[int, ...]]] = {
    "spacing/actual": ("spacing", LEADER_COLOR),
    "spacing/optimal": ("optimal", OPTIMAL_COLOR),
    "spacing/believed": ("believed", BELIEVED_COLOR[:3]),
    "deviation": ("deviation", DEVIATION_COLOR),
    "regret": ("regret", REGRET_COLOR),
    "speed/leader": ("leader", LEADER_COLOR),
    "speed/follower": ("follower", FOLLOWER_COLOR),
    "speed/estimated": ("estimated", ESTIMATE_COLOR),
    **{f"{group}/{s}": (s, SENSOR_COLORS[s]) for group in ("readings", "attack", "weights", "policy_weights") for s in SENSORS},
}
#: The one timeline of a recording: seconds since the episode's reset (a duration), k * dt at step k.
TIMELINE = "sim_time"
# Plot legends sit in the right top corner, past the end of the data: every plot's time axis runs
# from 0 to duration / (1 - legend_share(its labels)), and the legend box is narrower than that right
# share of the plot. The box is about LEGEND_BASE_PX + LEGEND_CHAR_PX per character of the longest
# label wide (the viewer's default font, measured on its screenshots); a plot is at least
# PLOT_WIDTH_PX wide in a viewer 1600 pixels wide (two plots side by side in three fifths of it).
LEGEND_BASE_PX, LEGEND_CHAR_PX, PLOT_WIDTH_PX = 36.0, 6.5, 440.0
NAMESPACE = uuid.UUID("6f1d2b8e-3c4a-5e6f-8a9b-0c1d2e3f4a5b")  # recording ids are uuid5 in it


@dataclass
class EpisodeTrace:
    """What was logged for one episode, one entry per step 0..N.

    State quantities (spacing, speeds, deviation, regret) start at the reset (step 0); the moves of
    a step (readings, attack, weights, estimated speed) exist from step 1 and are NaN at step 0.
    """

    index: int
    seed: int
    defender: str
    attacker: str
    dt: float
    step: np.ndarray
    spacing: np.ndarray
    optimal_spacing: np.ndarray
    believed_spacing: np.ndarray
    deviation: np.ndarray
    regret: np.ndarray
    leader_speed: np.ndarray
    follower_speed: np.ndarray
    estimated_speed: np.ndarray
    readings: np.ndarray  # (N+1, 4)
    attack: np.ndarray  # (N+1, 4)
    weights: np.ndarray  # (N+1, 4), as fused
    policy_weights: np.ndarray  # (N+1, 4), the defender's own, before the spacing feedback
    frame_steps: list[int] = field(default_factory=list)
    collision_step: int | None = None

    @property
    def time(self) -> np.ndarray:
        return self.step * self.dt


@dataclass
class RecordingSummary:
    path: Path
    application_id: str
    recording_id: str
    results: list[EpisodeResult]  # as hwattack.evaluation.run_episode scored the episodes
    traces: list[EpisodeTrace]
    steps: int  # env steps played, all episodes
    frames: int  # images logged, all episodes
    bytes: int
    seconds: float


# ---------------------------------------------------------------------------------------------
# recording


def recording_id_for(application_id: str, seed: int, episodes: int, defender: str, attacker: str,
                     round_label: str | None, scenario: ScenarioConfig) -> str:
    """A deterministic recording id: uuid5 of the seed and of everything else that fixes the content,
    so the same inputs give the same id and two different recordings never merge in the viewer."""
    key = json.dumps(
        [application_id, seed, episodes, defender, attacker, round_label, scenario.model_dump(mode="json")],
        sort_keys=True,
    )
    return str(uuid.uuid5(NAMESPACE, key))


def record_episodes(
    path: str | Path,
    scenario: ScenarioConfig,
    defender: Callable[[], Player],
    attacker: Callable[[], Player],
    episodes: int,
    seed: int,
    frame_every: int = 10,
    application_id: str = "hwattack",
    round_label: str | None = None,
) -> RecordingSummary:
    """Play ``episodes`` seeded episodes (seeds ``seed``, ``seed + 1``, ...) and write one .rrd file.

    ``frame_every`` = K logs the highway-env picture at steps 0, K, 2K, ... and at the last step;
    0 logs no pictures. The file is written to a temporary name next to ``path`` and renamed over it
    at the end, so an interrupted recording never leaves a half-written ``path``.
    """
    import rerun as rr

    _check_recording(episodes, frame_every)
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    defender_name = defender().name
    attacker_name = attacker().name
    rec_id = recording_id_for(application_id, seed, episodes, defender_name, attacker_name, round_label, scenario)
    platoon = scenario.platoon.followers > 1
    play = _play_platoon_episodes if platoon else _play_pair_episodes

    started = time.perf_counter()
    stream = None
    with atomic_target(path) as tmp:
        try:
            stream = rr.RecordingStream(application_id, recording_id=rec_id)
            blueprint = platoon_blueprint(episodes, scenario) if platoon else default_blueprint(episodes, scenario)
            stream.save(tmp, default_blueprint=blueprint)
            stream.set_log_time_enabled(False)
            stream.set_log_tick_enabled(False)
            title = (f"platoon of {scenario.platoon.followers}: " if platoon else "") + f"{defender_name} vs {attacker_name}, seed {seed}"
            stream.send_recording_name(title + (f", {round_label}" if round_label else ""))
            if not platoon:
                stream.log("about", rr.TextDocument(_about_text(scenario, frame_every), media_type="text/markdown"), static=True)
            results, traces, frames = play(stream, scenario, defender, attacker, episodes, seed, frame_every, round_label)
            try:
                stream.flush()
                stream.disconnect()  # closes the file sink and writes the footer
                stream = None
            except RuntimeError as e:  # rerun's file-writer thread died: it says why only in its log
                raise _sink_error(e, tmp, path) from None
        finally:
            if stream is not None:
                stream.disconnect()
    return RecordingSummary(
        path=path,
        application_id=application_id,
        recording_id=rec_id,
        results=results,
        traces=traces,
        steps=sum(r.steps for r in results),
        frames=frames,
        bytes=path.stat().st_size,
        seconds=time.perf_counter() - started,
    )


def _play_pair_episodes(stream, scenario, defender, attacker, episodes, seed, frame_every, round_label):
    """The recorded pair episodes: (results, traces, frames)."""
    env = evaluation.make_eval_env(scenario)
    # make_eval_env creates the env without a render mode; its config already renders offscreen
    # (highway-env sets offscreen_rendering when the mode is not "human"), so this only lets
    # env.render() return the picture. It draws from no random generator of the env.
    env.render_mode = "rgb_array"
    results: list[EpisodeResult] = []
    traces: list[EpisodeTrace] = []
    try:
        for i in range(episodes):
            player = defender()
            recorder = _EpisodeRecorder(stream, env, i, seed + i, frame_every, round_label, player.name)
            result = evaluation.run_episode(env, player, attacker, seed + i, observer=recorder)
            recorder.finish(result)
            results.append(result)
            traces.append(recorder.trace())
    finally:
        env.close()
    return results, traces, sum(len(t.frame_steps) for t in traces)


def _check_recording(episodes: int, frame_every: int) -> None:
    if episodes < 1:
        raise ValueError(f"episodes must be >= 1, got {episodes}")
    if frame_every < 0:
        raise ValueError(f"frame_every must be >= 0 (0: no pictures), got {frame_every}")
    if frame_every and os.environ.get("SDL_VIDEODRIVER") == "dummy":
        raise ValueError(
            "SDL_VIDEODRIVER=dummy makes highway-env skip drawing (blank frames); unset it or set it to "
            "'offscreen', or record with frame_every=0"
        )


def _sink_error(e: RuntimeError, tmp: Path, path: Path) -> OSError:
    """An OSError for ``path`` when rerun could not write the temp file: ENOSPC when the disk is
    full (measured before the temp file is removed), else EIO with rerun's own words."""
    if shutil.disk_usage(tmp.parent).free < 1 << 20:
        return OSError(errno.ENOSPC, os.strerror(errno.ENOSPC), str(path))
    return OSError(errno.EIO, f"rerun could not write it ({e})", str(path))


class _EpisodeRecorder:
    """Logs one episode. Pictures and events go out as they happen; the series and the road view are
    collected per step and sent as columns when the episode ends (one call per entity instead of one
    per entity and step: the same rows, at a fraction of the cost)."""

    def __init__(self, stream, env, index: int, seed: int, frame_every: int, round_label: str | None,
                 defender: str):
        self.stream, self.env = stream, env
        self.index, self.seed = index, seed
        self.frame_every = frame_every
        self.round_label = round_label
        self.prefix = f"episode_{index}"
        self.dt = float(env.params.dt)
        self.rows: list[dict] = []
        self.frame_steps: list[int] = []
        self.collision_step: int | None = None
        self.believed = 0.0
        self.names: dict[str, str] = {"defender": defender}
        # the defender's own weights are a series of their own only where they can differ from the fused
        self.groups = ("readings", "attack", "weights") + (("policy_weights",) if spacing_feedback_on(env.params) else ())

    # --------------------------------------------------------------- hooks

    def on_reset(self, info: dict) -> None:
        import rerun as rr

        self.names["attacker"] = str(info.get("opponent"))
        self._log_static()
        self.believed = float(info["spacing"])
        self._set_time(0)
        self.stream.log(
            "events",
            rr.TextLog(
                f"episode {self.index} start{self._label()}: defender {self.names['defender']} vs attacker "
                f"{self.names['attacker']}, seed {self.seed}",
                level="INFO",
            ),
        )
        self._collect(0, info, move=False)
        self._maybe_frame(0, last=False)

    def on_step(self, info: dict, done: bool) -> None:
        import rerun as rr

        k = int(self.env.step_count)
        # The follower has no position sensor: it dead-reckons the gap with its speed estimate,
        # d_b(n+1) = d_b(n) + T (v_est(n) - v_follower(n+1)), from the true gap at the reset.
        self.believed += self.dt * (float(info["estimated_speed"]) - float(info["follower_speed"]))
        self._collect(k, info, move=True)
        self._set_time(k)
        if info["crashed"] and self.collision_step is None:
            self.collision_step = k
            self.stream.log(
                "events",
                rr.TextLog(f"episode {self.index}: collision at step {k} (t = {k * self.dt:.1f} s)", level="WARN"),
            )
        self._maybe_frame(k, last=done)

    def finish(self, result: EpisodeResult) -> None:
        import rerun as rr

        self._send_columns()
        self.names["defender"] = result.defender
        self._set_time(result.steps)
        self.stream.log(
            "events",
            rr.TextLog(
                f"episode {self.index} end{self._label()}: defender {result.defender} vs attacker {result.attacker}, "
                f"{result.steps} steps, mean |deviation| {result.mean_abs_deviation:.3g} m, "
                f"final |deviation| {result.final_abs_deviation:.3g} m, mean regret {result.mean_regret:.3g} m^2, "
                f"{'COLLISION' if result.collided else 'no collision'}",
                level="WARN" if result.collided else "INFO",
            ),
        )

    # --------------------------------------------------------------- logging

    def _label(self) -> str:
        return f" [{self.round_label}]" if self.round_label else ""

    def _set_time(self, k: int) -> None:
        self.stream.set_time(TIMELINE, duration=k * self.dt)

    def _log_static(self) -> None:
        """Series styling and the parts of the road view that never change, once per episode."""
        import rerun as rr

        log = self.stream.log
        for entity, (name, color) in SERIES_STYLES.items():
            if entity.split("/")[0] == "policy_weights" and "policy_weights" not in self.groups:
                continue
            log(f"{self.prefix}/plots/{entity}", rr.SeriesLines(colors=[color], names=[name], widths=[1.5]), static=True)
        r = f"{self.prefix}/road"
        for entity, label in ROAD_LABELS.items():
            log(
                f"{r}/{entity}",
                rr.Boxes2D.from_fields(half_sizes=[(CAR_LENGTH / 2, CAR_WIDTH / 2)], labels=[label], radii=[0.08]),
                static=True,
            )
        half = LANE_WIDTH / 2
        x0, x1 = -CAR_LENGTH - 200.0, 400.0
        log(
            f"{r}/lane",
            rr.LineStrips2D([[(x0, -half), (x1, -half)], [(x0, half), (x1, half)]], colors=[(90, 90, 90)], radii=[0.05]),
            static=True,
        )

    def _collect(self, k: int, info: dict, move: bool) -> None:
        nan4 = np.full(len(SENSORS), np.nan)
        self.rows.append(
            {
                "step": k,
                "spacing": float(info["spacing"]),
                "optimal_spacing": float(info["optimal_spacing"]),
                "believed_spacing": self.believed,
                "deviation": float(info["deviation"]),
                "regret": float(info["regret"]),
                "leader_speed": float(info["leader_speed"]),
                "follower_speed": float(info["follower_speed"]),
                "estimated_speed": float(info["estimated_speed"]) if move else np.nan,
                "readings": np.asarray(info["readings"], dtype=float) if move else nan4,
                "attack": np.asarray(info["attack"], dtype=float) if move else nan4,
                "weights": np.asarray(info["weights"], dtype=float) if move else nan4,
                "policy_weights": np.asarray(info["policy_weights"], dtype=float) if move else nan4,
                "crashed": bool(info["crashed"]),
            }
        )

    def _send_columns(self) -> None:
        import rerun as rr

        tr = self.trace()
        p = f"{self.prefix}/plots"
        send = self.stream.send_columns

        def times(mask):
            return [rr.TimeColumn(TIMELINE, duration=tr.step[mask] * self.dt)]

        every = np.ones(len(tr.step), dtype=bool)
        moves = tr.step > 0
        state = {
            "spacing/actual": tr.spacing,
            "spacing/optimal": tr.optimal_spacing,
            "spacing/believed": tr.believed_spacing,
            "deviation": tr.deviation,
            "regret": tr.regret,
            "speed/leader": tr.leader_speed,
            "speed/follower": tr.follower_speed,
        }
        for entity, values in state.items():
            send(f"{p}/{entity}", indexes=times(every), columns=rr.Scalars.columns(scalars=values))
        send(f"{p}/speed/estimated", indexes=times(moves), columns=rr.Scalars.columns(scalars=tr.estimated_speed[moves]))
        for group in self.groups:
            data = getattr(tr, group)
            for j, s in enumerate(SENSORS):
                send(f"{p}/{group}/{s}", indexes=times(moves), columns=rr.Scalars.columns(scalars=data[moves, j]))

        # Road view, follower frame: the follower's front bumper at x = 0, the leader's rear at the
        # spacing, the target (a ghost follower) where the follower's front would hold the optimal
        # spacing, i.e. at x = deviation, and the believed leader's rear at the believed spacing.
        crashed = np.array([row["crashed"] for row in self.rows])
        rear = {
            "follower": np.full(len(tr.step), -CAR_LENGTH),
            "leader": tr.spacing,
            "target": tr.deviation - CAR_LENGTH,
            "believed_leader": tr.believed_spacing,
        }
        for entity, x in rear.items():
            centers = np.stack([x + CAR_LENGTH / 2, np.full_like(x, ROAD_OFFSETS[entity])], axis=1)
            color = np.array(ROAD_COLORS[entity] + (255,) * (4 - len(ROAD_COLORS[entity])), dtype=np.uint8)
            colors = np.tile(color, (len(x), 1))
            if entity in ("follower", "leader"):
                colors[crashed] = CRASH_COLOR
            send(
                f"{self.prefix}/road/{entity}",
                indexes=times(every),
                columns=rr.Boxes2D.columns(centers=centers, colors=colors),
            )

    def _maybe_frame(self, k: int, last: bool) -> None:
        import rerun as rr

        if not self.frame_every:
            return
        if k % self.frame_every == 0 or last:
            frame = self.env.render()
            self.stream.log(f"{self.prefix}/frame", rr.Image(frame))
            self.frame_steps.append(k)

    def trace(self) -> EpisodeTrace:
        def col(key):
            return np.array([row[key] for row in self.rows], dtype=float)

        return EpisodeTrace(
            index=self.index,
            seed=self.seed,
            defender=self.names.get("defender", "?"),
            attacker=self.names.get("attacker", "?"),
            dt=self.dt,
            step=np.array([row["step"] for row in self.rows], dtype=np.int64),
            spacing=col("spacing"),
            optimal_spacing=col("optimal_spacing"),
            believed_spacing=col("believed_spacing"),
            deviation=col("deviation"),
            regret=col("regret"),
            leader_speed=col("leader_speed"),
            follower_speed=col("follower_speed"),
            estimated_speed=col("estimated_speed"),
            readings=np.stack([row["readings"] for row in self.rows]),
            attack=np.stack([row["attack"] for row in self.rows]),
            weights=np.stack([row["weights"] for row in self.rows]),
            policy_weights=np.stack([row["policy_weights"] for row in self.rows]),
            frame_steps=list(self.frame_steps),
            collision_step=self.collision_step,
        )


def spacing_feedback_on(scenario: ScenarioConfig) -> bool:
    """Whether the spacing feedback (``scenario.spacing_feedback``) can move a weight: a positive gain."""
    return scenario.spacing_feedback.gain > 0


def _about_text(scenario: ScenarioConfig, frame_every: int) -> str:
    frames = f"every {frame_every} steps and at the last step" if frame_every else "not recorded"
    own = " (fused, and its own before the spacing feedback)" if spacing_feedback_on(scenario) else ""
    return f"""# hwattack recording

One tab per episode; each episode has its own clock, `sim_time` in seconds, starting at 0 at its
reset (step k is at k * {scenario.dt:g} s). The plots' legends sit past the end of the data.

* `episode_i/frame`: the highway-env picture ({frames}).
* `episode_i/road`: the road in metres in the follower's frame: its front bumper at x = 0.
  `leader` (orange) sits at the true spacing; `target` (grey ghost follower) is where the follower's
  front would hold the optimal safe spacing o(v) = {scenario.spacing.standstill:g} m + {scenario.spacing.headway:g} s * v
  behind the leader; `believed_leader` (olive) is where the follower believes the leader
  is: the spacing dead-reckoned from the reset with its *estimated* leader speed,
  d_b(n+1) = d_b(n) + T (v_est(n) - v_follower(n+1)). Under a biased estimate the believed leader stays
  put while the real one closes in.
* `episode_i/plots`: spacing (actual, optimal, believed) [m], deviation = spacing - o [m], regret =
  deviation^2 [m^2], speeds [m/s], and per sensor the readings the defender saw [m/s], the attacker's
  injection [m/s] and the defender's weights{own}. A step's moves (readings, attack, weights,
  estimated speed) start at step 1; the state starts at the reset (step 0).
* `events`: episode start, collision and end, with the defender, the attacker and the metrics.
"""


def legend_share(labels: list[str]) -> float:
    """The right share of a plot's width that a legend of ``labels`` takes (LEGEND_BASE_PX, above)."""
    return (LEGEND_BASE_PX + LEGEND_CHAR_PX * max(len(label) for label in labels)) / PLOT_WIDTH_PX


def time_axis_end(duration: float, labels: list[str]) -> float:
    """[s] where the plots' time axis ends: the data fill 0..``duration``, the legend of ``labels``
    the rest."""
    return duration / (1.0 - legend_share(labels))


def _time_series_view(origin: str, name: str, labels: list[str], end: float, **kwargs):
    """A plot of the series named ``labels`` on a time axis from 0 to ``end`` seconds: a legend in the
    right top corner, past the data, when there are several; none for one (the title names it)."""
    import rerun as rr
    import rerun.blueprint as rrb

    legend = rrb.PlotLegend(corner=rrb.Corner2D.RightTop, visible=len(labels) > 1)
    axis = rrb.TimeAxis(view_range=rr.TimeRange(start=rrb.TimeRangeBoundary.absolute(seconds=0.0),
                                                end=rrb.TimeRangeBoundary.absolute(seconds=end)))
    return rrb.TimeSeriesView(origin=origin, name=name, plot_legend=legend, axis_x=axis, **kwargs)


def follow_plots(scenario: ScenarioConfig) -> list[tuple[str, str, list[str]]]:
    """The plots of a pair's tab, in grid order: (entity under ``episode_i/plots``, title, the names
    of its series). The defender's own weights get a plot only with the spacing feedback on."""
    def names(group):
        return [name for entity, (name, _) in SERIES_STYLES.items() if entity == group or entity.startswith(group + "/")]

    feedback = spacing_feedback_on(scenario)
    plots = [
        ("spacing", "spacing [m]", names("spacing")),
        ("speed", "speeds [m/s]", names("speed")),
        ("deviation", "deviation [m]", names("deviation")),
        ("regret", "regret [m^2]", names("regret")),
        ("readings", "readings [m/s] (and the true leader speed)", names("readings") + [SERIES_STYLES["speed/leader"][0]]),
        ("attack", "injection [m/s]", names("attack")),
        ("weights", "weights (fused)" if feedback else "weights", names("weights")),
    ]
    if feedback:
        plots.append(("policy_weights", "the defender's own weights (before the spacing feedback)", names("policy_weights")))
    return plots


def default_blueprint(episodes: int, scenario: ScenarioConfig):
    """One tab per episode: the picture, the road view and the events on the left, the plots on the
    right, all on one time axis in seconds with the legends past the data."""
    import rerun.blueprint as rrb

    optimal = scenario.spacing.standstill + scenario.spacing.headway * scenario.leader.mean_speed
    # the rows: the target's, the cars' and the believed leader's, with the labels under each box
    bounds = rrb.VisualBounds2D(x_range=(-CAR_LENGTH - 8.0, 1.6 * optimal + 12.0),
                                y_range=(-ROAD_ROW - CAR_WIDTH, ROAD_ROW + CAR_WIDTH + 3.0))
    plots = follow_plots(scenario)
    end = time_axis_end(scenario.duration, [label for _, _, labels in plots if len(labels) > 1 for label in labels])

    def tab(i: int):
        p = f"episode_{i}"
        views = []
        for group, title, labels in plots:
            extra = {"axis_y": rrb.ScalarAxis(range=(0.0, 1.0))} if group.endswith("weights") else {}
            if group == "readings":
                extra["contents"] = ["$origin/**", f"{p}/plots/speed/leader"]
            views.append(_time_series_view(f"{p}/plots/{group}", title, labels, end, **extra))
        return rrb.Horizontal(
            rrb.Vertical(
                rrb.Spatial2DView(origin=f"{p}/frame", name="highway-env"),
                rrb.Spatial2DView(origin=f"{p}/road", name="road [m], follower frame", visual_bounds=bounds),
                rrb.Tabs(rrb.TextLogView(origin="events", name="events"), rrb.TextDocumentView(origin="about", name="about")),
                row_shares=[2, 2, 1],
            ),
            rrb.Grid(*views, grid_columns=2),
            column_shares=[2, 3],
            name=f"episode {i}",
        )

    return rrb.Blueprint(
        rrb.Tabs(*[tab(i) for i in range(episodes)], active_tab=0),
        rrb.TimePanel(timeline=TIMELINE, state="collapsed"),
        rrb.BlueprintPanel(state="collapsed"),
        rrb.SelectionPanel(state="collapsed"),
    )


# ---------------------------------------------------------------------------------------------
# PNG summary


def write_png_summary(path_png: str | Path, trace: EpisodeTrace, title: str | None = None) -> Path:
    """Plot one episode's series (the ones in the recording) into a PNG, written atomically."""
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure

    path_png = Path(path_png)
    path_png.parent.mkdir(parents=True, exist_ok=True)
    t = trace.time

    def rgb(c):
        return tuple(v / 255 for v in c[:3])

    # with the spacing feedback the fused weights jump with its pick: the policy's own get a panel
    feedback = not np.allclose(np.nan_to_num(trace.policy_weights), np.nan_to_num(trace.weights))
    fig = Figure(figsize=(11, 15 if feedback else 13), layout="constrained")
    FigureCanvasAgg(fig)
    axes = fig.subplots(7 if feedback else 6, 1, sharex=True)
    ax = axes[0]
    ax.plot(t, trace.leader_speed, color=rgb(LEADER_COLOR), label="leader")
    ax.plot(t, trace.follower_speed, color=rgb(FOLLOWER_COLOR), label="follower")
    ax.plot(t, trace.estimated_speed, color=rgb(ESTIMATE_COLOR), label="estimated leader", lw=0.8)
    ax.set_ylabel("speed [m/s]")
    ax = axes[1]
    ax.plot(t, trace.spacing, color=rgb(LEADER_COLOR), label="spacing")
    ax.plot(t, trace.optimal_spacing, color=rgb(OPTIMAL_COLOR), label="optimal spacing", ls="--")
    ax.plot(t, trace.believed_spacing, color=rgb(BELIEVED_COLOR), label="believed spacing", alpha=0.7)
    ax.set_ylabel("spacing [m]")
    ax = axes[2]
    ax.plot(t, trace.deviation, color=rgb(DEVIATION_COLOR), label="deviation")
    ax.axhline(0.0, color="0.7", lw=0.6)
    ax.set_ylabel("deviation [m]")
    panels = [(axes[3], trace.readings, "readings [m/s]"), (axes[4], trace.attack, "injection [m/s]"),
              (axes[5], trace.weights, "weights (fused)" if feedback else "weights")]
    if feedback:
        panels.append((axes[6], trace.policy_weights, "own weights\n(before feedback)"))
    for ax, data, label in panels:
        for j, s in enumerate(SENSORS):
            ax.plot(t, data[:, j], color=rgb(SENSOR_COLORS[s]), label=s, lw=0.8)
        ax.set_ylabel(label)
    axes[3].plot(t, trace.leader_speed, color=rgb(LEADER_COLOR), label="leader (true)", lw=1.2)
    for ax in axes[5:]:
        ax.set_ylim(-0.02, 1.02)
    if trace.collision_step is not None:
        for ax in axes:
            ax.axvline(trace.collision_step * trace.dt, color="red", lw=1.0)
    for ax in axes:
        ax.legend(loc="upper left", bbox_to_anchor=(1.005, 1.0), fontsize=7, frameon=False)  # beside the data, never on it
        ax.grid(alpha=0.3)
    axes[-1].set_xlabel("time [s]")
    fig.suptitle(
        title or f"episode {trace.index}: defender {trace.defender} vs attacker {trace.attacker}, seed {trace.seed}"
    )
    return atomic_savefig(fig, path_png, dpi=100)


# ---------------------------------------------------------------------------------------------
# viewing


@dataclass
class ViewPlan:
    rrd: Path
    argv: list[str] | None  # None: nothing to run (no display and no --web)
    url: str | None
    message: str


def rerun_executable() -> str:
    """The ``rerun`` CLI of this environment (next to the Python interpreter), else the one on PATH."""
    here = Path(sys.executable).parent / ("rerun.exe" if sys.platform.startswith("win") else "rerun")
    if here.is_file():
        return str(here)
    found = shutil.which("rerun")
    if found is None:
        raise FileNotFoundError("the `rerun` executable was not found; install rerun-sdk in this environment")
    return found


def newest_rrd(target: str | Path) -> Path:
    """``target`` itself if it is a file, else the newest .rrd below the folder ``target``."""
    target = Path(target)
    if target.is_file():
        if target.suffix != ".rrd":
            raise ValueError(f"{str(target)!r} is not a .rrd file")
        return _check_rrd_header(target)
    if not target.is_dir():
        raise ValueError(f"{str(target)!r} does not exist")
    files = [p for p in target.rglob("*.rrd") if p.is_file() and not p.name.startswith(".")]
    if not files:
        raise ValueError(f"no .rrd file in {str(target)!r}; write one with `hwattack record {target}`")
    return _check_rrd_header(max(files, key=lambda p: (p.stat().st_mtime, str(p))))


def _check_rrd_header(path: Path) -> Path:
    with path.open("rb") as f:
        if f.read(3) != b"RRF":  # Rerun's file magic ("RRF2" in 0.41)
            raise ValueError(f"{str(path)!r} is not a Rerun recording (no RRF header)")
    return path


def has_display(environ=None) -> bool:
    environ = os.environ if environ is None else environ
    if sys.platform in ("darwin", "win32"):
        return True
    return bool(environ.get("DISPLAY") or environ.get("WAYLAND_DISPLAY"))


def plan_view(target: str | Path, web: bool = False, port: int = 9090, grpc_port: int = 9876,
              environ=None) -> ViewPlan:
    """What ``hwattack view`` runs, without running it."""
    rrd = newest_rrd(target)
    exe = rerun_executable()
    if web:
        proxy = f"rerun+http://127.0.0.1:{grpc_port}/proxy"
        url = f"http://127.0.0.1:{port}/?url={quote(proxy, safe='')}"
        argv = [exe, "--web-viewer", "--bind", "127.0.0.1", "--web-viewer-port", str(port), "--port", str(grpc_port),
                str(rrd)]
        message = (
            f"serving {rrd} on 127.0.0.1 only; open {url}\n"
            f"from another machine forward both ports first: ssh -L {port}:127.0.0.1:{port} "
            f"-L {grpc_port}:127.0.0.1:{grpc_port} HOST  (Ctrl-C stops the server)"
        )
        return ViewPlan(rrd, argv, url, message)
    if not has_display(environ):
        return ViewPlan(
            rrd,
            None,
            None,
            f"no display here (DISPLAY and WAYLAND_DISPLAY are unset), so the native viewer cannot open {rrd}; "
            f"run `hwattack view {target} --web` and open the printed URL (through an SSH tunnel), or copy the "
            f"file to a machine with a display and run `rerun {rrd.name}`",
        )
    return ViewPlan(rrd, [exe, str(rrd)], None, f"opening {rrd} in the native viewer")


def view(target: str | Path, web: bool = False, port: int = 9090, grpc_port: int = 9876,
         echo: Callable[[str], None] = print) -> int:
    """Open the newest recording of ``target`` (a run folder or a .rrd file); returns the exit code.

    Native viewer when there is a display; with ``web`` a web viewer bound to 127.0.0.1 (blocks until
    Ctrl-C); with neither, only explains what to do and returns 1.
    """
    plan = plan_view(target, web, port, grpc_port)
    echo(plan.message)
    if plan.argv is None:
        return 1
    try:
        return subprocess.call(plan.argv)
    except KeyboardInterrupt:
        return 0


# ---------------------------------------------------------------------------------------------
# Platoon recordings

#: The colours of the followers the attacker does not reach, in their order down the string, the
#: same in the plots, the road view and the highway-env picture: apart from one another, from the
#: leader's orange, the attacked followers' magenta and a collision's red, and from the road's grey.
#: A string with more such followers than colours starts the list again.
FOLLOWER_SERIES_COLORS = [(31, 119, 180), (44, 160, 44), (30, 30, 30), (23, 190, 207), (128, 128, 0),
                          (40, 40, 140), (150, 230, 60), (170, 170, 170), (240, 210, 0), (150, 190, 255)]
ATTACKED_MARK = (200, 40, 200)  # magenta, as in the highway-env picture
PLATOON_LINE_WIDTH = 2.0  # [px] the series per follower


def platoon_colors(followers: int, attacked) -> list[tuple[int, int, int]]:
    """Follower k + 1's colour at index k: magenta when ``attacked`` (pair indices 0 .. followers-1)
    holds k, else the next of FOLLOWER_SERIES_COLORS."""
    colors, free = [], 0
    for k in range(followers):
        if k in attacked:
            colors.append(ATTACKED_MARK)
        else:
            colors.append(FOLLOWER_SERIES_COLORS[free % len(FOLLOWER_SERIES_COLORS)])
            free += 1
    return colors


def platoon_name(k: int, attacked) -> str:
    """Follower k + 1's name in the legends: its number, as on its box in the road view."""
    return f"{k + 1} (attacked)" if k in attacked else str(k + 1)


def _play_platoon_episodes(stream, scenario, defender, attacker, episodes, seed, frame_every, round_label):
    """The recorded platoon episodes (scenario.platoon.followers > 1): (results, no traces, frames).
    The episodes of :func:`hwattack.evaluation.run_platoon_episode` itself, one defender player per
    follower; a PlatoonEnv only draws the picture of the chain it holds."""
    from hwattack.envs.platoon import PlatoonEnv

    env = PlatoonEnv(config=scenario.model_dump(), render_mode="rgb_array" if frame_every else None)
    results, frames = [], 0
    defender_name, attacker_name = defender().name, attacker().name
    try:
        for i in range(episodes):
            env.reset(seed=seed + i)  # the picture's road and vehicles for this episode
            recorder = _PlatoonRecorder(stream, env, i, seed + i, frame_every)
            players = [defender() for _ in range(env.followers)]
            result = evaluation.run_platoon_episode(env.platoon, players, attacker, seed + i, defender_name,
                                                    attacker_name, observer=recorder)
            recorder.finish(result)
            results.append(result)
            frames += recorder.frames
    finally:
        env.close()
    return results, [], frames


class _PlatoonRecorder:
    """Logs one platoon episode (an observer of run_platoon_episode): the series per follower and
    the road view go out as columns at the end, pictures as they happen."""

    def __init__(self, stream, env, index: int, seed: int, frame_every: int):
        self.stream, self.env, self.index, self.seed, self.frame_every = stream, env, index, seed, frame_every
        self.prefix = f"episode_{index}"
        self.dt = float(env.params.dt)
        self.attacked = set(env.platoon.attacked)
        self.colors = platoon_colors(env.followers, self.attacked)
        self.rows: list[list[dict]] = []
        self.frames = 0

    def name(self, k: int) -> str:
        return platoon_name(k, self.attacked)

    def on_reset(self, infos: list[dict]) -> None:
        import rerun as rr

        log = self.stream.log
        width = [PLATOON_LINE_WIDTH]
        for k in range(len(infos)):
            for group in ("deviation", "regret", "speed", "estimation_error"):
                log(f"{self.prefix}/plots/{group}/follower_{k + 1}",
                    rr.SeriesLines(colors=[self.colors[k]], names=[self.name(k)], widths=width), static=True)
        log(f"{self.prefix}/plots/speed/leader", rr.SeriesLines(colors=[LEADER_COLOR], names=["leader"], widths=width), static=True)
        for group in ("attack", "weights"):
            for s in SENSORS:
                log(f"{self.prefix}/plots/{group}/{s}", rr.SeriesLines(colors=[SENSOR_COLORS[s]], names=[s], widths=[1.5]), static=True)
        self._set_time(0)
        self.stream.log("events", rr.TextLog(f"episode {self.index} start: platoon of {len(infos)}, attacked "
                                             f"{sorted(k + 1 for k in self.attacked)}, seed {self.seed}", level="INFO"))
        self.rows.append(infos)
        self._frame(0, last=False)

    def on_step(self, infos: list[dict], done: bool) -> None:
        import rerun as rr

        self.rows.append(infos)
        k = len(self.rows) - 1
        self._set_time(k)
        crashed = [j + 1 for j, i in enumerate(infos) if i["crashed"]]
        if crashed:
            self.stream.log("events", rr.TextLog(f"episode {self.index}: collision of follower(s) {crashed} at step {k}", level="WARN"))
        self._frame(k, last=done)

    def finish(self, result) -> None:
        import rerun as rr

        self._send_columns()
        self._set_time(result.steps)
        per = ", ".join(f"{v:.3g}" for v in result.follower_mean_abs_deviation)
        self.stream.log("events", rr.TextLog(
            f"episode {self.index} end: {result.defender} vs {result.attacker}, {result.steps} steps, mean |deviation| per "
            f"follower [{per}] m, amplification {result.amplification:.3g}, {'COLLISION' if result.collided else 'no collision'}",
            level="WARN" if result.collided else "INFO"))

    def _set_time(self, k: int) -> None:
        self.stream.set_time(TIMELINE, duration=k * self.dt)

    def _frame(self, k: int, last: bool) -> None:
        import rerun as rr

        if self.frame_every and (k % self.frame_every == 0 or last):
            self.env.place_vehicles()
            for vehicle, color in zip(self.env.vehicles[1:], self.colors):
                if not vehicle.crashed:  # a collision's red stays
                    vehicle.color = color
            self.stream.log(f"{self.prefix}/frame", rr.Image(self.env.render()))
            self.frames += 1

    def _send_columns(self) -> None:
        import rerun as rr

        steps = np.arange(len(self.rows))
        send = self.stream.send_columns

        def times(mask):
            return [rr.TimeColumn(TIMELINE, duration=steps[mask] * self.dt)]

        every, moves = np.ones(len(steps), dtype=bool), steps > 0
        p = f"{self.prefix}/plots"
        n = len(self.rows[0])
        column = lambda key, k: np.array([row[k][key] for row in self.rows], dtype=float)  # noqa: E731
        for k in range(n):
            send(f"{p}/deviation/follower_{k + 1}", indexes=times(every), columns=rr.Scalars.columns(scalars=column("deviation", k)))
            send(f"{p}/regret/follower_{k + 1}", indexes=times(every), columns=rr.Scalars.columns(scalars=column("regret", k)))
            send(f"{p}/speed/follower_{k + 1}", indexes=times(every), columns=rr.Scalars.columns(scalars=column("follower_speed", k)))
            error = column("estimated_speed", k) - column("leader_speed", k)
            send(f"{p}/estimation_error/follower_{k + 1}", indexes=times(moves), columns=rr.Scalars.columns(scalars=error[moves]))
        send(f"{p}/speed/leader", indexes=times(every), columns=rr.Scalars.columns(scalars=column("leader_speed", 0)))
        watched = min(self.attacked)
        for group, key in (("attack", "attack"), ("weights", "weights")):
            data = np.stack([np.asarray(row[watched][key], dtype=float) for row in self.rows[1:]])
            for j, s in enumerate(SENSORS):
                send(f"{p}/{group}/{s}", indexes=times(moves), columns=rr.Scalars.columns(scalars=data[:, j]))
        # Road view in the leader's frame: the leader's rear bumper at x = 0, the string behind it.
        spacing = np.stack([column("spacing", k) for k in range(n)], axis=1)
        rears = np.concatenate([np.zeros((len(steps), 1)), -np.cumsum(spacing + CAR_LENGTH, axis=1)], axis=1)
        crashed = np.stack([column("crashed", k) for k in range(n)], axis=1) > 0
        for v in range(n + 1):
            name = "leader" if v == 0 else f"follower_{v}"
            color = LEADER_COLOR if v == 0 else self.colors[v - 1]
            colors = np.tile(np.array(color + (255,), dtype=np.uint8), (len(steps), 1))
            hit = crashed[:, v - 1] if v > 0 else crashed[:, 0]
            colors[hit] = CRASH_COLOR
            centers = np.stack([rears[:, v] + CAR_LENGTH / 2, np.zeros(len(steps))], axis=1)
            self.stream.log(f"{self.prefix}/road/{name}", rr.Boxes2D.from_fields(
                half_sizes=[(CAR_LENGTH / 2, CAR_WIDTH / 2)], labels=["leader" if v == 0 else str(v)], radii=[0.08]), static=True)
            send(f"{self.prefix}/road/{name}", indexes=times(every), columns=rr.Boxes2D.columns(centers=centers, colors=colors))


def platoon_plots(scenario: ScenarioConfig) -> list[tuple[str, str, list[str]]]:
    """The plots of a platoon's tab: (entity under ``episode_i/plots``, title, the names of its
    series); the first four are the grid on the right, in its order, the last two sit on the left."""
    attacked = {k - 1 for k in scenario.platoon.attacked}
    followers = [platoon_name(k, attacked) for k in range(scenario.platoon.followers)]
    return [
        ("deviation", "deviation per follower [m]", followers),
        ("speed", "speeds [m/s]", ["leader"] + followers),
        ("regret", "regret per follower [m^2]", followers),
        ("estimation_error", "estimate - predecessor speed [m/s]", followers),
        ("attack", "injection on the first attacked follower [m/s]", list(SENSORS)),
        ("weights", "its weights", list(SENSORS)),
    ]


def platoon_blueprint(episodes: int, scenario: ScenarioConfig):
    """One tab per episode: on the left the picture and the road view of the whole string, the first
    attacked follower's injection and weights, and the events; on the right the four plots with a
    series per follower (a colour each, the attacked followers in magenta), two by two, tall enough
    for the legend of the leader and 8 followers in a viewer 900 pixels high (the viewer cuts a
    legend taller than about three quarters of its plot). All on one time axis in seconds, the
    legends past the data."""
    import rerun.blueprint as rrb

    n = scenario.platoon.followers
    length = (n + 1) * (scenario.spacing.standstill + scenario.spacing.headway * scenario.leader.mean_speed + CAR_LENGTH)
    bounds = rrb.VisualBounds2D(x_range=(-length - 5.0, CAR_LENGTH + 5.0), y_range=(-length / 8, length / 8))
    plots = platoon_plots(scenario)
    end = time_axis_end(scenario.duration, [label for _, _, labels in plots for label in labels])

    def tab(i: int):
        p = f"episode_{i}"
        views = {group: _time_series_view(f"{p}/plots/{group}", title, labels, end,
                                          **({"axis_y": rrb.ScalarAxis(range=(0.0, 1.0))} if group == "weights" else {}))
                 for group, title, labels in plots}
        return rrb.Horizontal(
            rrb.Vertical(
                rrb.Spatial2DView(origin=f"{p}/frame", name="highway-env"),
                rrb.Spatial2DView(origin=f"{p}/road", name="road [m], leader frame", visual_bounds=bounds),
                views.pop("attack"),
                views.pop("weights"),
                rrb.TextLogView(origin="events", name="events"),
                row_shares=[1, 1, 1.5, 1.5, 1],
            ),
            rrb.Grid(*views.values(), grid_columns=2),
            column_shares=[2, 3],
            name=f"episode {i}",
        )

    return rrb.Blueprint(rrb.Tabs(*[tab(i) for i in range(episodes)], active_tab=0),
                         rrb.TimePanel(timeline=TIMELINE, state="collapsed"),
                         rrb.BlueprintPanel(state="collapsed"), rrb.SelectionPanel(state="collapsed"))
