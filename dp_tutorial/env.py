"""Push-T, the pushing task of Diffusion Policy (Chi et al., 2023, Sec. V), as a gymnasium env.

A kinematic disc (the agent) follows a commanded target through a PD controller and pushes a
T-shaped block into a fixed goal pose inside a 512 x 512 walled workspace. Physics is pymunk,
reward is shapely polygon overlap, drawing is OpenCV. The file imports only numpy, pymunk,
shapely, cv2 and gymnasium, so it can be copied alone.

Faithful to the released demonstrations (``pusht_cchi_v7_replay.zarr``): an episode's recorded
actions, replayed from its recorded first state, give back its states, keypoints and frames
(``tests/test_env.py``; figures in ``docs/results.md``). That takes the original's actual, not
obvious, values: the block's mass properties, friction 0, and the order and place in which the
scene is built (which contact Chipmunk solves first when the agent starts inside the T depends
on the collision tree's history). The constants below say why each is what it is.
"""

from __future__ import annotations

import math

import cv2
import gymnasium as gym
import numpy as np
import pymunk
import shapely
from gymnasium import spaces

# ----------------------------------------------------------------------------------------------
# Task constants (pixels, seconds, radians)

WORKSPACE_SIZE = 512
SIM_HZ = 100  # physics rate
CONTROL_HZ = 10  # one action per 10 physics steps
SUBSTEPS = SIM_HZ // CONTROL_HZ
DT = 1.0 / SIM_HZ
K_P, K_V = 100.0, 20.0  # PD gains of the agent's target tracking
AGENT_RADIUS = 15.0
WALL_RADIUS = 2.0
WALLS = (((5, 506), (5, 5)), ((5, 5), (506, 5)), ((506, 5), (506, 506)), ((5, 506), (506, 506)))

# The T in its body frame (scale 30, length 4): a 120 x 30 bar and a 30 x 90 stem.
TEE_BAR = ((-60.0, 30.0), (60.0, 30.0), (60.0, 0.0), (-60.0, 0.0))
TEE_STEM = ((-15.0, 30.0), (-15.0, 120.0), (15.0, 120.0), (15.0, 30.0))
_TEE_BOXES = np.array([TEE_BAR, TEE_STEM])  # (2, 4, 2)
# Its outline as one polygon (for overlap): same area, 6300 px^2, as the two boxes.
TEE_OUTLINE = ((-60.0, 0.0), (60.0, 0.0), (60.0, 30.0), (15.0, 30.0),
               (15.0, 120.0), (-15.0, 120.0), (-15.0, 30.0), (-60.0, 30.0))  # fmt: skip
# A bounding circle: every point of the T lies within TEE_REACH of body-frame TEE_MIDDLE.
TEE_MIDDLE = (0.0, 45.0)
TEE_REACH = max(math.dist(TEE_MIDDLE, v) for v in TEE_BAR + TEE_STEM)  # 76.5

# Mass properties, found by replaying the demonstrations: the original passed mass 1 and moment
# 2 * moment_for_poly(1, bar) = 3000 (the bar twice) and put the centre of gravity at the mean of
# the boxes' centroids, (0, 45), not the area-weighted (0, 40.7). These "wrong" values recorded
# the data; the true ones do not replay it. Only moment / mass matters (nothing else moves).
TEE_MASS, TEE_MOMENT, TEE_CENTER_OF_GRAVITY = 1.0, 3000.0, (0.0, 45.0)
# Friction 0 everywhere: the original's `body.friction = 1` is ignored by pymunk (friction lives
# on shapes), and friction 1 on the shapes does not replay the demonstrations.
FRICTION = 0.0

# Where the original built the agent and the T before moving them to the start state. Up to
# pymunk 7.3 building there first replays the demonstrations; pymunk 7.4 (Munk2D 2.4) files the
# moved shapes differently, and there building at the start state fits best.
DEFAULT_AGENT_XY, DEFAULT_BLOCK_XY = (256.0, 400.0), (256.0, 300.0)
BUILD_AT_DEFAULT_POSES = tuple(int(v) for v in pymunk.version.split(".")[:2]) < (7, 4)

GOAL_POSE = (256.0, 256.0, math.pi / 4)  # x, y, angle of the T's body origin
SUCCESS_COVERAGE = 0.95  # terminated above this; reward = clip(coverage / 0.95, 0, 1)
MAX_EPISODE_STEPS = 300  # the paper's episode limit: 30 s at 10 Hz
# Where the human demonstrations stop: their median coverage after the last action (few pass
# SUCCESS_COVERAGE; tests/test_env.py). Success means doing better than that.
DEMO_END_COVERAGE = 0.90

# The dataset's 9 block keypoints in the T's body frame, in `data/keypoint`'s order: a least-
# squares fit over all frames (each frame's keypoints rotated back by its recorded pose).
TEE_KEYPOINTS = np.array([
    [9.26952, 90.04107], [-60.98330, -1.18696], [60.91293, -1.39302],
    [-0.27046, 25.54368], [-14.06535, 122.81584], [39.00275, 32.85765],
    [-39.96640, 32.72952], [-16.82448, 62.86315], [23.54163, -1.70012],
])  # fmt: skip


# ----------------------------------------------------------------------------------------------
# Geometry: poses (x, y, angle) -> world points, coverage


def to_world_frame(local, pose) -> np.ndarray:
    """Body-frame points (N, 2) -> world points (N, 2) for a body origin at ``pose``."""
    x, y, angle = pose
    c, s = math.cos(angle), math.sin(angle)
    return np.asarray(local, dtype=float) @ np.array([[c, -s], [s, c]]).T + (x, y)  # (N, 2)


def to_body_frame(points, pose) -> np.ndarray:
    """World points (..., 2) -> the same points in the frame of a body at ``pose`` (x, y,
    angle): the inverse of ``to_world_frame``."""
    x, y, angle = pose
    c, s = math.cos(angle), math.sin(angle)
    return (np.asarray(points, dtype=float) - (x, y)) @ np.array([[c, -s], [s, c]])  # R^T (p - o)


def tee_polygons(pose) -> np.ndarray:
    """The T's two boxes (bar, stem) at ``pose`` as world vertices (2, 4, 2)."""
    return to_world_frame(_TEE_BOXES.reshape(8, 2), pose).reshape(2, 4, 2)  # (8, 2) -> (2, 4, 2)


def block_keypoints(pose) -> np.ndarray:
    """The 9 dataset keypoints (9, 2) of a block at ``pose`` = (x, y, angle)."""
    return to_world_frame(TEE_KEYPOINTS, pose)


def tee_shape(pose) -> shapely.Polygon:
    """The T at ``pose`` as one shapely polygon."""
    return shapely.Polygon(to_world_frame(TEE_OUTLINE, pose))


def _tee_middle(pose) -> tuple[float, float]:
    """World position of the T's bounding-circle centre (plain floats: called every step)."""
    x, y, angle = pose
    c, s = math.cos(angle), math.sin(angle)
    return x + c * TEE_MIDDLE[0] - s * TEE_MIDDLE[1], y + s * TEE_MIDDLE[0] + c * TEE_MIDDLE[1]


_GOAL_SHAPE = tee_shape(GOAL_POSE)
shapely.prepare(_GOAL_SHAPE)


def coverage(block_pose, goal_pose=GOAL_POSE) -> float:
    """Fraction of the goal T's area covered by the block T, in [0, 1]."""
    if math.dist(_tee_middle(block_pose), _tee_middle(goal_pose)) > 2 * TEE_REACH:
        return 0.0  # bounding circles apart: no need to ask GEOS
    goal = _GOAL_SHAPE if tuple(goal_pose) == GOAL_POSE else tee_shape(goal_pose)
    return shapely.intersection(goal, tee_shape(block_pose)).area / goal.area


# ----------------------------------------------------------------------------------------------
# Rendering: an OpenCV re-creation of the original pygame drawing, at 512 x 512, then resized.

WHITE = (255, 255, 255)
GOAL_COLOR = (144, 238, 144)  # LightGreen
BLOCK_COLOR = (119, 136, 153)  # LightSlateGray: outline; fill is its light_color
AGENT_COLOR = (65, 105, 225)  # RoyalBlue: rim; inner disc is its light_color
WALL_COLOR = (211, 211, 211)  # LightGray
ACTION_COLOR = (255, 0, 0)
# pymunk's debug-draw fill ("light_color"): each channel * 1.2, capped at 255.
_BLOCK_FILL, _AGENT_FILL = (tuple(min(int(c * 1.2), 255) for c in color)
                            for color in (BLOCK_COLOR, AGENT_COLOR))  # fmt: skip


def _pixel(points: np.ndarray) -> np.ndarray:
    """World points -> integer pixels, rounding half to even as Python's round() (pygame)."""
    return np.rint(points).astype(np.int32)


def _outline(canvas, corners: list, color, radius: int = 2) -> None:
    """pymunk's (Diffusion Policy-patched) debug outline of a polygon, integer ``corners``: per
    edge a 4-px pygame line, a quad of half-width ``radius`` (with the original's abs() "normal",
    which collapses on some slopes) and a disc per corner. Plain Python: for 4 edges it beats
    numpy's overhead."""
    for i, (x1, y1) in enumerate(corners):
        x2, y2 = corners[(i + 1) % len(corners)]
        # pygame.draw.line(width=4) spans offsets -1..2 across the edge's minor axis.
        ux, uy = (1, 0) if abs(x1 - x2) <= abs(y1 - y2) else (0, 1)
        band = [(x1 - ux, y1 - uy), (x2 - ux, y2 - uy), (x2 + 2 * ux, y2 + 2 * uy),
                (x1 + 2 * ux, y1 + 2 * uy)]  # fmt: skip
        cv2.fillConvexPoly(canvas, np.array(band, np.int32), color, cv2.LINE_8)
        nx, ny = abs(y2 - y1), abs(x2 - x1)  # the original's abs() "normal"; edges are never 0
        scale = radius / math.hypot(nx, ny)
        nx, ny = round(nx * scale), round(ny * scale)
        quad = [(x1 - nx, y1 - ny), (x1 + nx, y1 + ny), (x2 + nx, y2 + ny), (x2 - nx, y2 - ny)]
        cv2.fillConvexPoly(canvas, np.array(quad, np.int32), color, cv2.LINE_8)
        cv2.circle(canvas, (x1, y1), radius, color, -1, cv2.LINE_8)  # (x2, y2) is the next x1


def _background() -> tuple[np.ndarray, np.ndarray]:
    """The static scene (white, goal T, walls) and a mask of the wall pixels."""
    canvas = np.full((WORKSPACE_SIZE, WORKSPACE_SIZE, 3), WHITE, np.uint8)
    for box in tee_polygons(GOAL_POSE):
        cv2.fillPoly(canvas, [_pixel(box)], GOAL_COLOR, cv2.LINE_8)
    walls = canvas.copy()
    for a, b in WALLS:
        _outline(walls, [a, b], WALL_COLOR)
    return walls, np.any(walls != canvas, axis=2)


_BACKGROUND, _WALL_MASK = _background()
# Each wall is a 5-px-wide rectangle but for its rounded ends: repaint walls as filled rectangles
# (one OpenCV call each, cheaper than numpy assignment), keeping the few pixels that are not wall.
_WALL_RECTS = [((min(ax, bx) - 2, min(ay, by) - 2), (max(ax, bx) + 2, max(ay, by) + 2))
               for (ax, ay), (bx, by) in WALLS]  # fmt: skip  (corners, inclusive)
_in_rects = np.zeros(_WALL_MASK.shape, bool)
for (_x0, _y0), (_x1, _y1) in _WALL_RECTS:
    _in_rects[_y0 : _y1 + 1, _x0 : _x1 + 1] = True
assert not (_WALL_MASK & ~_in_rects).any(), "walls must lie inside their rectangles"
_WALL_GAPS = np.nonzero(_in_rects & ~_WALL_MASK)  # (rows, cols) of the rounded corners
_WALL_BAND = 12  # every wall pixel lies within this many pixels of the border
assert not _WALL_MASK[_WALL_BAND:-_WALL_BAND, _WALL_BAND:-_WALL_BAND].any()
# Walls are drawn last, over whatever reached them; an agent or block (with its 2-px outline)
# inside these bounds reached none.
_CLEAR_LO, _CLEAR_HI = _WALL_BAND + 3, WORKSPACE_SIZE - 1 - _WALL_BAND - 3


class Renderer:
    """Draws states as the original did, into reusable 512 x 512 surfaces (filling a fresh array
    costs more than copying into one); the block layer is redrawn only when the block's pixels
    move. One per env; not for use from several threads at once."""

    def __init__(self):
        self._canvas, self._block_layer = np.empty_like(_BACKGROUND), np.empty_like(_BACKGROUND)
        self._block_key = b""  # the block pixels the block layer shows; none yet

    def __call__(self, state, size: int = 96, action=None) -> np.ndarray:
        """Draw ``state`` = [agent_x, agent_y, block_x, block_y, block_angle] as an RGB uint8
        image (size, size, 3); ``action`` (x, y), if given, gets a red cross (videos only)."""
        if len(state) != 5:
            raise ValueError(f"state must be 5 numbers [agent_x, agent_y, block_x, block_y, "
                             f"angle], got {state!r}")  # fmt: skip
        if not (isinstance(size, int) and size > 0):
            raise ValueError(f"size must be a positive int, got {size!r}")
        block_pixels = _pixel(tee_polygons(state[2:5]))  # (2, 4, 2)
        if (key := block_pixels.tobytes()) != self._block_key:
            np.copyto(self._block_layer, _BACKGROUND)
            for pixels in block_pixels:  # (4, 2) each
                cv2.fillPoly(self._block_layer, [pixels], _BLOCK_FILL, cv2.LINE_8)
                _outline(self._block_layer, pixels.tolist(), BLOCK_COLOR)
            self._block_key = key
        canvas = self._canvas
        np.copyto(canvas, self._block_layer)  # (512, 512, 3): goal, then the block
        center = tuple(_pixel(np.asarray(state[:2], dtype=float)).tolist())
        cv2.circle(canvas, center, int(AGENT_RADIUS), AGENT_COLOR, -1, cv2.LINE_8)
        cv2.circle(canvas, center, int(AGENT_RADIUS) - 4, _AGENT_FILL, -1, cv2.LINE_8)
        ax, ay = state[:2]
        if (min(ax, ay) - AGENT_RADIUS < _CLEAR_LO or max(ax, ay) + AGENT_RADIUS > _CLEAR_HI
                or block_pixels.min() < _CLEAR_LO or block_pixels.max() > _CLEAR_HI):
            kept = canvas[_WALL_GAPS]  # (n, 3)
            for corner_a, corner_b in _WALL_RECTS:
                cv2.rectangle(canvas, corner_a, corner_b, WALL_COLOR, -1)
            canvas[_WALL_GAPS] = kept
        frame = canvas.copy() if size == WORKSPACE_SIZE else cv2.resize(canvas, (size, size))
        if action is not None:
            mark = tuple(int(v) for v in np.asarray(action, dtype=float) / WORKSPACE_SIZE * size)
            cv2.drawMarker(frame, mark, ACTION_COLOR, cv2.MARKER_CROSS,
                           max(1, round(8 / 96 * size)), max(1, round(size / 96)))  # fmt: skip
        return frame


render_frame = Renderer()  # a shared default: render_frame(state, size=96, action=None)


# ----------------------------------------------------------------------------------------------
# Physics: one pymunk space per episode

try:  # counting through pymunk's C binding skips building a ContactPointSet: cheaper
    from pymunk._chipmunk_cffi import lib as _chipmunk
except (ImportError, AttributeError):  # a pymunk without that private module: the public API
    _chipmunk = None


class PushTPhysics:
    """The pymunk world: walls, the kinematic agent and the T, built at a given state.

    ``legacy=True`` sets the block's position before its angle, as the paper's test environments
    did: pymunk rotates a body about its centre of gravity, so the origin then moves away from
    the requested (x, y). The default sets the angle first, so the origin lands exactly there.
    """

    def __init__(self, state, legacy: bool = False):
        self.space = pymunk.Space()
        self.space.gravity = (0.0, 0.0)
        self.space.damping = 0.0  # velocities vanish unless pushed: quasi-static pushing
        walls = [pymunk.Segment(self.space.static_body, a, b, WALL_RADIUS) for a, b in WALLS]
        self.space.add(*walls)
        self.agent = pymunk.Body(body_type=pymunk.Body.KINEMATIC)
        agent_shape = pymunk.Circle(self.agent, AGENT_RADIUS)
        self.block = pymunk.Body(TEE_MASS, TEE_MOMENT)
        tee_shapes = [pymunk.Poly(self.block, box) for box in (TEE_BAR, TEE_STEM)]
        self.block.center_of_gravity = TEE_CENTER_OF_GRAVITY
        for shape in (*walls, agent_shape, *tee_shapes):
            shape.friction = FRICTION
        # Added walls, agent, bar, stem: the order (and, below, where) decides which contact
        # Chipmunk solves first when the agent starts inside the T (module docstring).
        bodies_and_shapes = (self.agent, agent_shape, self.block, *tee_shapes)
        if BUILD_AT_DEFAULT_POSES:  # as the original: add at its default poses, then move
            self.agent.position, self.block.position = DEFAULT_AGENT_XY, DEFAULT_BLOCK_XY
            self.space.add(*bodies_and_shapes)
        self._place(state, legacy)
        if not BUILD_AT_DEFAULT_POSES:  # pymunk 7.4: add them at the start state
            self.space.add(*bodies_and_shapes)
        self.n_contacts = 0
        if hasattr(self.space, "on_collision"):  # pymunk 7
            self.space.on_collision(post_solve=self._count_contacts)
        else:  # pymunk 6: every shape has collision type 0
            self.space.add_collision_handler(0, 0).post_solve = self._count_contacts
        self.space.step(DT)  # let the placement take effect (resolves any initial overlap)

    def _place(self, state, legacy: bool) -> None:
        self.agent.position = (float(state[0]), float(state[1]))
        position, angle = (float(state[2]), float(state[3])), float(state[4])
        if legacy:  # assigned left to right: position, then angle (the class docstring)
            self.block.position, self.block.angle = position, angle
        else:
            self.block.angle, self.block.position = angle, position

    def _count_contacts(self, arbiter: pymunk.Arbiter, space: pymunk.Space, data) -> None:
        self.n_contacts += (_chipmunk.cpArbiterGetCount(arbiter._arbiter) if _chipmunk
                            else len(arbiter.contact_point_set.points))  # over a control period

    @property
    def contacts_per_step(self) -> int:
        """Contact points per physics step over the last control period, rounded up: the
        original's ``ceil(sum / 10)``, which is what the dataset's ``n_contacts`` records."""
        return -(-self.n_contacts // SUBSTEPS)

    def step(self, target_x: float, target_y: float) -> int:
        """Track the target for one control period (10 physics steps); return contact points.
        The PD update is the original's, term by term: the same rounding, so the same replay."""
        self.n_contacts = 0
        agent, space = self.agent, self.space
        for _ in range(SUBSTEPS):
            (px, py), (vx, vy) = agent.position, agent.velocity
            ax = K_P * (target_x - px) + K_V * (0.0 - vx)
            ay = K_P * (target_y - py) + K_V * (0.0 - vy)
            agent.velocity = (vx + ax * DT, vy + ay * DT)
            space.step(DT)
        return self.n_contacts

    @property
    def state(self) -> np.ndarray:
        """[agent_x, agent_y, block_x, block_y, block_angle mod 2 pi] (5,); block (x, y) is the
        T's body origin (the middle of the bar's top edge), not its centre of gravity."""
        (ax, ay), (bx, by) = self.agent.position, self.block.position
        return np.array([ax, ay, bx, by, self.block.angle % (2 * math.pi)])


# ----------------------------------------------------------------------------------------------
# The gymnasium environment

OBS_TYPES = ("state", "keypoints", "image")


class PushTEnv(gym.Env):
    """Push-T with observations ``state`` (5,), ``keypoints`` (20,) or ``image``
    ({"image": float32 (3, render_size, render_size) in [0, 1], "agent_pos": float32 (2,)}).

    Actions: the agent's target (x, y) in pixels, clipped to ``[0, 512]^2`` (further out it would
    only press the agent against the walls; clipping keeps the agent, and its drawing, inside).
    ``reset(seed=s)`` draws the start state as the original did from ``np.random.RandomState(s)``
    (seeds 100000..100049 are the paper's test episodes, with ``legacy=True``);
    ``options={"reset_to_state": s5}`` starts from a given state instead.
    """

    metadata = {"render_modes": ["rgb_array"], "render_fps": CONTROL_HZ}

    def __init__(self, obs_type: str = "state", legacy: bool = False, render_size: int = 96,
                 render_mode: str | None = "rgb_array", render_action: bool = True):
        if obs_type not in OBS_TYPES:
            raise ValueError(f"obs_type must be one of {OBS_TYPES}, got {obs_type!r}")
        if not (isinstance(render_size, int) and render_size > 0):
            raise ValueError(f"render_size must be a positive int, got {render_size!r}")
        if render_mode not in (None, *self.metadata["render_modes"]):
            raise ValueError(f"render_mode must be None or 'rgb_array', got {render_mode!r}")
        self.obs_type, self.legacy, self.render_size = obs_type, legacy, render_size
        self.render_mode, self.render_action = render_mode, render_action
        ws = float(WORKSPACE_SIZE)
        self.action_space = spaces.Box(0.0, ws, shape=(2,), dtype=np.float64)
        if obs_type == "state":
            high = np.array([ws, ws, ws, ws, 2 * math.pi])
            self.observation_space = spaces.Box(np.zeros(5), high, dtype=np.float64)
        elif obs_type == "keypoints":
            # Keypoints of a T touching a wall can poke a little past the workspace.
            self.observation_space = spaces.Box(-ws, 2 * ws, shape=(20,), dtype=np.float64)
        else:
            self.observation_space = spaces.Dict({
                "image": spaces.Box(0.0, 1.0, (3, render_size, render_size), np.float32),
                "agent_pos": spaces.Box(0.0, ws, (2,), np.float32),
            })  # fmt: skip
        self._physics: PushTPhysics | None = None
        self._start_rng: np.random.RandomState | None = None
        self._last_action: np.ndarray | None = None
        self._coverage_cache: tuple[tuple, float] = ((), 0.0)  # (block pose, its coverage)
        self._renderer = Renderer()

    def _draw_start_state(self, seed: int | None) -> np.ndarray:
        """The original's draw: agent x, y in [50, 450), block x, y in [100, 400), any angle."""
        if seed is not None or self._start_rng is None:
            # Gymnasium convention: a seed restarts the stream; no seed continues it.
            seed = int(self.np_random.integers(2**31)) if seed is None else seed
            self._start_rng = np.random.RandomState(seed)
        rs = self._start_rng  # drawn in the original's order: agent x, y, block x, y, angle
        return np.array([rs.randint(50, 450), rs.randint(50, 450), rs.randint(100, 400),
                         rs.randint(100, 400), rs.randn() * 2 * np.pi - np.pi], dtype=np.float64)

    def reset(self, *, seed: int | None = None, options: dict | None = None):
        super().reset(seed=seed)
        start = (options or {}).get("reset_to_state")
        state = np.asarray(self._draw_start_state(seed) if start is None else start, np.float64)
        if state.shape != (5,) or not np.all(np.isfinite(state)):  # drawn states always pass
            raise ValueError("reset_to_state must be 5 finite numbers [agent_x, agent_y, block_x, "
                             f"block_y, block_angle], got {start!r}")
        self._physics = PushTPhysics(state, legacy=self.legacy)
        self._last_action = None
        return self._observe(), self._info()

    def step(self, action):
        if self._physics is None:
            raise RuntimeError("PushTEnv.step() called before reset(): call reset() first")
        action = np.asarray(action, dtype=np.float64)
        if action.shape != (2,) or not np.all(np.isfinite(action)):
            raise ValueError(f"action must be 2 finite numbers (target x, y), got {action!r}")
        self._last_action = action = np.clip(action, self.action_space.low, self.action_space.high)
        self._physics.step(action[0], action[1])
        info = self._info()
        reward = float(np.clip(info["coverage"] / SUCCESS_COVERAGE, 0.0, 1.0))
        return self._observe(), reward, info["is_success"], False, info

    def _observe(self):
        state = self._physics.state
        if self.obs_type == "state":
            return state
        if self.obs_type == "keypoints":
            return np.concatenate([block_keypoints(state[2:5]).ravel(), state[:2]])  # (20,)
        frame = self._renderer(state, self.render_size)  # (H, W, 3) uint8
        image = np.moveaxis(frame, -1, 0).astype(np.float32) / 255.0  # (3, H, W) in [0, 1]
        return {"image": image, "agent_pos": state[:2].astype(np.float32)}

    def _info(self) -> dict:
        physics = self._physics
        block_pose = np.array([*physics.block.position, physics.block.angle])
        if (key := tuple(block_pose)) != self._coverage_cache[0]:  # the block often rests: reuse
            self._coverage_cache = (key, coverage(block_pose))
        cover = self._coverage_cache[1]
        return {"pos_agent": np.array(physics.agent.position),
                "vel_agent": np.array(physics.agent.velocity), "block_pose": block_pose,
                "goal_pose": np.array(GOAL_POSE), "n_contacts": physics.contacts_per_step,
                "coverage": cover, "is_success": cover > SUCCESS_COVERAGE}

    def render(self, size: int | None = None) -> np.ndarray | None:
        """RGB uint8 frame (size, size, 3) of the current state, default ``render_size``; marks
        the last action when ``render_action`` (never drawn into observations)."""
        if self.render_mode is None:
            return None
        if self._physics is None:
            raise RuntimeError("PushTEnv.render() called before reset(): call reset() first")
        action = self._last_action if self.render_action else None
        return self._renderer(self._physics.state, size or self.render_size, action)


def replay(start_state, actions, legacy: bool = False, video_size: int | None = None):
    """Run ``actions`` (T, 2) from ``start_state`` (5,) in a fresh env: the states (T + 1, 5),
    start included, and, given ``video_size``, the T + 1 frames (video_size, video_size, 3) uint8
    with the actions marked."""
    actions = np.asarray(actions, dtype=np.float64)
    if actions.ndim != 2 or actions.shape[1] != 2:
        raise ValueError(f"actions must have shape (T, 2), got {actions.shape}")
    env = PushTEnv(legacy=legacy, render_size=video_size or 96)
    states = [env.reset(options={"reset_to_state": start_state})[0]]
    frames = [env.render()] if video_size else []
    for action in actions:
        states.append(env.step(action)[0])
        if video_size:
            frames.append(env.render())
    return np.stack(states), frames  # (T + 1, 5), [(H, W, 3)] * (T + 1)


ENV_ID = "dp_tutorial/PushT-v0"
if ENV_ID not in gym.registry:
    gym.register(id=ENV_ID, entry_point=f"{__name__}:PushTEnv", max_episode_steps=MAX_EPISODE_STEPS)
