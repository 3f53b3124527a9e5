"""Episode videos for ``veteranad evaluate --video N``: GIFs of the first N seeds per policy and scenario.

Each frame is one state the policy planned from: a top view in the ego frame (forward up, left to the left,
the region of the BEV label) with the road sampled from the env's ``RoadMap`` rasters, the other vehicles as
grey boxes and the ego in red, and the plans drawn as in the VeteranAD paper's figures:

- blue: the M modes P_f of a VeteranAD checkpoint policy (its ``last_modes``; built-in policies have none),
- orange: the plan the policy chose and the env executed,
- green (under the orange): the PDM-Closed expert's plan from the same state (the env's ``expert_plan`` label),

and over the truth what a VeteranAD checkpoint policy perceived in the forward pass of that plan (its
``last_perception``): its detected agent boxes (validity above the model's DETECTION_THRESHOLD) as magenta
outlines on the grey true vehicles, and the BEV cells it classed vehicle as a translucent cyan overlay (built-in
policies perceive nothing, so nothing more is drawn).  Beside the top view are the observation's camera images
(front-left, front, front-right).  After the last plan one more frame shows the state the episode ended in,
captioned with how it ended (route completed, collision, off road, time limit, or the failure), so a video has
``steps + 1`` frames, one per 0.5 s of simulated time.

The episodes run through ``envs.rollout.EpisodeRunner``, the benchmark's own episode loop, after the benchmark
and with as many worker processes, on the same seeds and with the same env overrides plus
``expert_plan_label=true`` (and the default camera rig where the benchmark ran without cameras).  Neither changes
the simulation, so a video shows the very episode the benchmark scored, and the benchmark numbers do not depend on
``--video``.

Frames are drawn with matplotlib (Agg canvas, no display) rather than highway-env's pygame viewer: that works
headless too, but draws a world-aligned, fixed-scale view with no plans on it.  GIF, not MP4: Pillow (with
matplotlib) writes GIFs; MP4 would need ffmpeg, which the project does not require.
"""

from __future__ import annotations

import dataclasses
import functools
from pathlib import Path
from typing import NamedTuple

import gymnasium as gym
import numpy as np
from matplotlib.backends.backend_agg import FigureCanvasAgg
from matplotlib.collections import LineCollection, PolyCollection
from matplotlib.colors import to_rgba
from matplotlib.figure import Figure
from matplotlib.lines import Line2D
from matplotlib.patches import Patch, Polygon
from PIL import Image

from envs.frames import box_corners, ego_to_world
from envs.metrics import EpisodeRecord
from envs.rollout import EpisodeRunner, EpisodeTask
from envs.scenarios import env_id
from envs.sensors import MARKING
from envs.tracker import PLAN_DT
from policies import make_policy, policy_label
from policies.checkpoint_policy import Perception
from rl_veteranad.common.config import merge
from rl_veteranad.common.files import replacing, run_name
from rl_veteranad.common.pools import map_in_workers

MODE_COLOUR = "#1f77b4"  # the paper's colours: modes blue, chosen plan orange, expert green
CHOSEN_COLOUR = "#ff7f0e"
EXPERT_COLOUR = "#2ca02c"
EGO_COLOUR = "#d62728"
VEHICLE_COLOUR = "#6b6b6b"
DETECTION_COLOUR = "#cc00cc"  # magenta and cyan: apart from every other colour of the frame
BEV_VEHICLE_RGBA = to_rgba("#00b7c7", alpha=0.5)  # translucent: the road and the true vehicles show through
OFF_ROAD_RGB = np.array([242, 242, 236], dtype=np.uint8)
ROAD_RGB = np.array([178, 178, 182], dtype=np.uint8)
VIEW_RESOLUTION = 0.2  # [m] ground sampling of the top view, the RoadMap's own raster resolution
DPI = 100  # the top view is one pixel per ground sample: VIEW_RESOLUTION x DPI metres per inch
CAPTION_IN = 0.45  # [in] above the panels
LEGEND_IN = 0.45  # [in] below them, two rows: a legend inside the top view would hide part of the scene
DEFAULT_RIG = "tiny"  # cameras for the video when the benchmark ran without any


class View(NamedTuple):
    """Ego-frame region of the top view [m]."""

    x_min: float
    x_max: float
    y_min: float
    y_max: float

    @classmethod
    def of_env_config(cls, config: dict) -> View:
        """The region of the env's BEV label: what the planner is taught to perceive."""
        bev = config["bev"]
        return cls(float(bev["x_min"]), float(bev["x_max"]), float(bev["y_min"]), float(bev["y_max"]))

    @property
    def extent(self) -> tuple[float, float, float, float]:
        """The region in top-view axes coordinates (left, right, bottom, top), as imshow takes it."""
        return -self.y_max, -self.y_min, self.x_min, self.x_max

    def cell_centres(self, resolution: float = VIEW_RESOLUTION) -> np.ndarray:
        """(H, W, 2) ego-frame (x, y) of the top-view pixels: row 0 at x_min (drawn at the bottom), column 0 at
        y_max (the left edge)."""
        xs = np.arange(self.x_min, self.x_max, resolution) + resolution / 2
        ys = self.y_max - (np.arange(0.0, self.y_max - self.y_min, resolution) + resolution / 2)
        return np.stack(np.meshgrid(xs, ys, indexing="ij"), axis=-1)


def _screen(xy_ego: np.ndarray) -> np.ndarray:
    """Ego-frame (x forward, y left) -> top-view axes coordinates (right, up) = (-y, x)."""
    xy_ego = np.asarray(xy_ego, dtype=np.float64)
    return np.stack([-xy_ego[..., 1], xy_ego[..., 0]], axis=-1)


def _outlines(rows: np.ndarray) -> np.ndarray:
    """Box corners (N, 4, 2) of rows (N, >= 5) laid out x, y, heading, length, width (the env's object boxes and
    the model's agent_boxes)."""
    return box_corners(rows[:, :2], rows[:, 2], rows[:, 3], rows[:, 4])


def _vehicle_cell_image(cells: np.ndarray) -> np.ndarray:
    """RGBA image (X, Y, 4) of BEV cells (X, Y) bool (first axis x, second y from y_min) for imshow with
    origin="lower" over View.extent: the columns reversed, since +y is drawn on the left."""
    image = np.zeros(cells.shape + (4,))
    image[cells] = BEV_VEHICLE_RGBA
    return image[:, ::-1]


def _path(plan: np.ndarray) -> np.ndarray:
    """A plan's poses (..., T, 3) as a polyline (..., T + 1, 2) from the ego, in axes coordinates."""
    plan = np.asarray(plan, dtype=np.float64)
    start = np.zeros(plan.shape[:-2] + (1, 2))
    return _screen(np.concatenate([start, plan[..., :2]], axis=-2))


@dataclasses.dataclass
class FrameScene:
    """What one frame shows; positions in the ego frame (x forward, y left)."""

    view: View
    ground: np.ndarray  # (H, W, 3) uint8, laid out as View.cell_centres
    vehicles: np.ndarray  # (N, 4, 2) box corners of the other vehicles and obstacles
    ego: np.ndarray  # (4, 2) box corners of the ego
    images: np.ndarray  # (N_cam, 3, H, W) uint8, in the order shown (top to bottom)
    camera_names: list[str]
    caption: str
    plan: np.ndarray | None = None  # (T, 3) the executed plan; None on the end frame
    expert: np.ndarray | None = None  # (T, 3) the PDM-Closed plan from this state
    modes: np.ndarray | None = None  # (M, T, 3) P_f of a multi-mode policy
    perception: Perception | None = None  # what a VeteranAD policy perceived, planning from this state


@functools.lru_cache(maxsize=8)
def _cell_centres(view: View) -> np.ndarray:
    """View.cell_centres, computed once per view (read only: shared by every frame)."""
    return view.cell_centres()


def ground_image(road_map, ego_position: np.ndarray, ego_heading: float, cells: np.ndarray) -> np.ndarray:
    """Top-view colours of ego-frame cell centres (H, W, 2): off-road, road, lane marking."""
    world, _ = ego_to_world(cells, None, ego_position, ego_heading)
    image = np.where(road_map.is_drivable(world)[..., None], ROAD_RGB, OFF_ROAD_RGB)
    image[road_map.marking_at(world)] = MARKING
    return image


def scene_of(env, observation: dict, caption: str, plan=None, expert=None, modes=None,
             perception=None) -> FrameScene:
    """The scene of the env's current state (``env``: the unwrapped TrajectoryDrivingEnv)."""
    view = View.of_env_config(env.config)
    ego = env.vehicle
    reach = float(np.hypot(max(-view.x_min, view.x_max), max(-view.y_min, view.y_max))) + 10.0
    boxes, _ = env.object_boxes(reach)  # every object, not only the agents_max rows of the observation
    order = np.argsort([-camera.yaw_deg for camera in env.rig.cameras])  # front-left, front, front-right
    return FrameScene(
        view=view,
        ground=ground_image(env.road_map, ego.position, ego.heading, _cell_centres(view)),
        vehicles=_outlines(boxes),
        ego=box_corners(np.zeros((1, 2)), np.zeros(1), np.array([ego.LENGTH]), np.array([ego.WIDTH]))[0],
        images=np.asarray(observation["images"])[order],
        camera_names=[env.rig.names[k] for k in order],
        caption=caption, plan=plan, expert=expert, modes=modes, perception=perception,
    )


# ------------------------------------------------------------------ drawing
class FrameRenderer:
    """One figure for every frame of a layout; each frame only updates the artists' data (a new figure per
    frame costs several times more)."""

    def __init__(self, view: View, camera_shape: tuple[int, int, int]):
        n_cameras, height, width = camera_shape
        self.view, self.camera_shape = view, tuple(camera_shape)
        top_h, top_w = ((high - low) / VIEW_RESOLUTION / DPI for low, high in ((view.x_min, view.x_max),
                                                                                (view.y_min, view.y_max)))
        camera_h = top_h / n_cameras  # the camera column is as tall as the top view
        camera_w = camera_h * width / height
        gap = 0.1
        fig_w, fig_h = top_w + camera_w + 3 * gap, LEGEND_IN + top_h + CAPTION_IN
        self.figure = Figure(figsize=(fig_w, fig_h), dpi=DPI)
        FigureCanvasAgg(self.figure)
        self.top = self.figure.add_axes((gap / fig_w, LEGEND_IN / fig_h, top_w / fig_w, top_h / fig_h))
        self._build_top_view()
        self.cameras, self.camera_images, self.camera_titles = [], [], []
        for k in range(n_cameras):
            bottom = LEGEND_IN + (n_cameras - 1 - k) * camera_h
            ax = self.figure.add_axes(((top_w + 2 * gap) / fig_w, bottom / fig_h, camera_w / fig_w,
                                       camera_h / fig_h))
            ax.set_axis_off()
            self.camera_images.append(ax.imshow(np.zeros((height, width, 3), np.uint8), interpolation="nearest"))
            self.camera_titles.append(ax.text(0.01, 0.97, "", transform=ax.transAxes, va="top", fontsize=8,
                                              color="white", bbox={"facecolor": "black", "alpha": 0.5, "pad": 1}))
            self.cameras.append(ax)
        self.caption = self.figure.text(0.5, 1.0 - CAPTION_IN / 2 / fig_h, "", ha="center", va="center", fontsize=9)

    def _build_top_view(self) -> None:
        v, ax = self.view, self.top
        extent = v.extent
        shape = _cell_centres(v).shape[:2] + (3,)
        # one ground sample per screen pixel: nothing to resample
        self.ground = ax.imshow(np.zeros(shape, np.uint8), extent=extent, origin="lower", interpolation="nearest",
                                zorder=0)
        # the perception lies over the truth: the BEV cells over the road, the detected outlines over the vehicles
        self.vehicle_cells = ax.imshow(np.zeros((1, 1, 4)), extent=extent, origin="lower", interpolation="nearest",
                                       zorder=1)
        self.vehicles = PolyCollection([], facecolors=VEHICLE_COLOUR, edgecolors="black", linewidths=0.5, zorder=2)
        self.detections = PolyCollection([], facecolors="none", edgecolors=DETECTION_COLOUR, linewidths=1.5,
                                         zorder=2.5)
        self.ego = Polygon(np.zeros((4, 2)), closed=True, facecolor=EGO_COLOUR, edgecolor="black", linewidth=0.8,
                           zorder=3)
        self.modes = LineCollection([], colors=MODE_COLOUR, linewidths=1.0, alpha=0.7, zorder=4)
        ax.add_collection(self.vehicles)
        ax.add_collection(self.detections)
        ax.add_patch(self.ego)
        ax.add_collection(self.modes)
        # the expert is drawn wide under the chosen plan, so a plan that follows the expert shows a green rim
        (self.expert,) = ax.plot([], [], color=EXPERT_COLOUR, linewidth=5.0, solid_capstyle="round", zorder=5)
        (self.plan,) = ax.plot([], [], color=CHOSEN_COLOUR, linewidth=2.5, marker="o", markersize=2.5,
                               solid_capstyle="round", zorder=6)
        ax.set_xlim(extent[:2])
        ax.set_ylim(extent[2:])
        ax.set_aspect("equal")
        ax.set_xticks([])
        ax.set_yticks([])
        self.figure.legend(handles=[Line2D([], [], color=MODE_COLOUR, linewidth=1.0, label="modes P_f"),
                                    Line2D([], [], color=CHOSEN_COLOUR, linewidth=2.5, label="chosen plan"),
                                    Line2D([], [], color=EXPERT_COLOUR, linewidth=5.0, label="expert (PDM-Closed)"),
                                    Polygon(np.zeros((4, 2)), facecolor=EGO_COLOUR, edgecolor="black", label="ego"),
                                    Polygon(np.zeros((4, 2)), facecolor=VEHICLE_COLOUR, edgecolor="black",
                                            label="vehicles"),
                                    Polygon(np.zeros((4, 2)), facecolor="none", edgecolor=DETECTION_COLOUR,
                                            linewidth=1.5, label="detected boxes"),
                                    Patch(facecolor=BEV_VEHICLE_RGBA, label="BEV vehicle cells")],
                           loc="lower center", bbox_to_anchor=(0.5, 0.0), ncols=4, fontsize=7, frameon=False)

    def render(self, scene: FrameScene) -> np.ndarray:
        """The frame (H, W, 3) uint8."""
        n, _, height, width = scene.images.shape
        if scene.view != self.view or (n, height, width) != self.camera_shape:
            raise ValueError(f"scene of view {scene.view} and cameras {scene.images.shape} drawn by a renderer for "
                             f"{self.view} and cameras {self.camera_shape}")
        self.ground.set_data(scene.ground)
        self.vehicles.set_verts(list(_screen(scene.vehicles)))
        self.ego.set_xy(_screen(scene.ego))
        self.modes.set_segments([] if scene.modes is None else list(_path(scene.modes)))
        perception = scene.perception
        self.detections.set_verts([] if perception is None else list(_screen(_outlines(perception.boxes))))
        self.vehicle_cells.set_visible(perception is not None)
        if perception is not None:
            grid = perception.grid
            self.vehicle_cells.set_data(_vehicle_cell_image(perception.vehicle_cells))
            self.vehicle_cells.set_extent(View(grid.x_min, grid.x_max, grid.y_min, grid.y_max).extent)
        for line, plan in ((self.plan, scene.plan), (self.expert, scene.expert)):
            line.set_data(*(_path(plan).T if plan is not None else ([], [])))
        for image, title, pixels, name in zip(self.camera_images, self.camera_titles, scene.images,
                                              scene.camera_names):
            image.set_data(pixels.transpose(1, 2, 0))
            title.set_text(name)
        self.caption.set_text(scene.caption)
        canvas = self.figure.canvas
        canvas.draw()
        return np.asarray(canvas.buffer_rgba())[..., :3].copy()

    def pixel(self, xy_ego) -> tuple[int, int]:
        """(row, column) in a rendered frame of an ego-frame point of the top view."""
        column, up = self.top.transData.transform(_screen(xy_ego))
        return int(self.figure.bbox.height - up), int(column)


def write_gif(frames: list[np.ndarray], path: Path, seconds_per_frame: float = PLAN_DT) -> None:
    """An endlessly looping GIF, written to a temporary file first so that a crash never leaves half a video."""
    images = [Image.fromarray(frame) for frame in frames]
    with replacing(path) as temporary:
        images[0].save(temporary, format="GIF", save_all=True, append_images=images[1:],
                       duration=round(1000 * seconds_per_frame), loop=0)


# ------------------------------------------------------------------ episodes
def ending(info: dict) -> str:
    """How an episode ended, from the last step's info."""
    if info["route_completed"]:
        return "route completed"
    if info["at_fault_collision"]:
        return "at-fault collision"
    if info["collision"]:
        return "collision, not at fault"
    if info["off_road"]:
        return "off road"
    return "time limit"


class FilmingEnv(gym.Wrapper):
    """Draws a frame of every state a plan is executed from, with that plan, and one of the final state.

    The plan is drawn before the step (the simulator then still shows the state it was planned from); the
    policy's modes and perception are read from its ``last_modes`` and ``last_perception`` if it has them.
    ``start`` names the next episode's policy and caption; ``finish`` draws the state a failed episode stopped in
    (an ended one is drawn in ``step``).
    """

    def __init__(self, env: gym.Env):
        super().__init__(env)
        self.renderers: dict[tuple, FrameRenderer] = {}
        self.frames: list[np.ndarray] = []
        self.policy, self.title = None, ""
        self._pending: tuple[dict, np.ndarray | None] | None = None  # state not yet drawn, and its expert plan

    def start(self, policy, title: str) -> None:
        self.policy, self.title = policy, title

    def reset(self, **kwargs):
        observation, labels = self.env.reset(**kwargs)
        self.frames = []
        self._pending = (observation, labels["expert_plan"])
        return observation, labels

    def step(self, action):
        # an invalid plan raises here as in the env's own step, before it is drawn
        plan = self.env.unwrapped.validate_plan(action)
        modes = getattr(self.policy, "last_modes", None)
        detail = "" if modes is None else f" | mode {modes.chosen} of {len(modes.plans)}"
        self._draw(detail, plan=plan, modes=None if modes is None else modes.plans,
                   perception=getattr(self.policy, "last_perception", None))
        result = self.env.step(action)
        observation, _, terminated, truncated, info = result
        self._pending = (observation, info["expert_plan"])
        if terminated or truncated:
            self.finish(ending(info))
        return result

    def finish(self, outcome: str) -> None:
        """Draw the state not yet drawn (none after an episode that ended in ``step``), captioned with how it
        ended."""
        if self._pending is not None:
            self._draw(f" | {outcome}")

    def _draw(self, detail: str, plan=None, modes=None, perception=None) -> None:
        observation, expert = self._pending
        self._pending = None
        env = self.env.unwrapped
        caption = f"{self.title} | t = {env.time:.1f} s | {env.vehicle.speed:.1f} m/s{detail}"
        scene = scene_of(env, observation, caption, plan=plan, expert=expert, modes=modes, perception=perception)
        key = (scene.view, scene.images.shape)
        if key not in self.renderers:
            n, _, height, width = scene.images.shape
            self.renderers[key] = FrameRenderer(scene.view, (n, height, width))
        self.frames.append(self.renderers[key].render(scene))


def filming_overrides(env_overrides: dict, env_config: dict) -> dict:
    """The benchmark's overrides plus what a video needs: the expert plan each step, and cameras."""
    extra = {"expert_plan_label": True}
    if not env_config["cameras"]:
        extra["cameras"] = DEFAULT_RIG
    return merge(env_overrides, extra, strict=False)


class Video(NamedTuple):
    path: Path
    frames: int
    record: EpisodeRecord  # the filmed episode, as the benchmark records it


def video_path(out_dir: Path, task: EpisodeTask) -> Path:
    return out_dir / f"{run_name([policy_label(task.policy)])}_{task.scenario}_{task.seed}.gif"


class Filmer:
    """Films episodes through the benchmark's own loop: an ``EpisodeRunner`` whose env cache holds a
    ``FilmingEnv`` per scenario, so the filmed episode is the one the benchmark scored."""

    def __init__(self, env_overrides: dict, env_configs: dict[str, dict], out_dir: Path):
        self.env_overrides, self.env_configs, self.out_dir = env_overrides, env_configs, out_dir
        self.runner = EpisodeRunner(env_overrides, make_policy)

    def film(self, task: EpisodeTask) -> Video:
        if task.scenario not in self.runner.envs:
            config = filming_overrides(self.env_overrides, self.env_configs[task.scenario])
            self.runner.envs[task.scenario] = FilmingEnv(gym.make(env_id(task.scenario), config=config))
        filming = self.runner.envs[task.scenario]
        filming.start(self.runner.policy(task.policy),
                      f"{policy_label(task.policy)} | {task.scenario} seed {task.seed}")
        record = self.runner.run(task)
        if record.failure is not None:
            filming.finish(f"failed at {record.failure}"[:120])
        path = video_path(self.out_dir, task)
        write_gif(filming.frames, path)
        return Video(path, len(filming.frames), record)

    def close(self) -> None:
        self.runner.close()


_worker_filmer: Filmer | None = None  # one per worker process, so its filming envs and policies live there


def _start_filming_worker(env_overrides: dict, env_configs: dict[str, dict], out_dir: Path) -> None:
    global _worker_filmer
    _worker_filmer = Filmer(env_overrides, env_configs, out_dir)


def _film_in_worker(task: EpisodeTask) -> Video:
    return _worker_filmer.film(task)


def write_videos(tasks: list[EpisodeTask], env_overrides: dict, env_configs: dict[str, dict],
                 out_dir: Path, workers: int = 1) -> list[Video]:
    """Film each task's episode into ``out_dir`` (``video_path``), in task order: in this process for
    ``workers == 1``, else in that many worker processes (rendering a frame costs more than simulating it)."""
    out_dir.mkdir(parents=True, exist_ok=True)
    if workers == 1:
        filmer = Filmer(env_overrides, env_configs, out_dir)
        videos = [filmer.film(task) for task in tasks]
        filmer.close()
        return videos
    return list(map_in_workers(_film_in_worker, tasks, min(workers, len(tasks)), _start_filming_worker,
                               (env_overrides, env_configs, out_dir)))
