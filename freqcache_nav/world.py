"""An episode rendered and stepped in MiniWorld (Farama), headless through EGL.

MiniWorld is an optional extra (``pip install -e .[sim]``) and needs Debian's ``libegl1
libegl-mesa0 libgl1-mesa-dri libgles2`` (``scripts/install.sh`` installs them where it runs as
root). Two facts shape this module:

- One live environment per process: MiniWorld compiles every environment's static geometry
  into the same OpenGL display list, so a second environment makes the first draw its walls.
  ``NavWorld`` is therefore a per-process singleton, re-used across episodes by ``reset``.
- The camera: MiniWorld's 1.5 m, level, 60 degree camera loses the goal from view at stopping
  distance; this task's robot carries it at 1.2 m, 20 degrees down, with a 70 degree field of view.

Motion is MiniWorld's own (``move_agent`` with its collision test, ``turn_agent``), with the
task's step sizes and no randomisation.
"""

from __future__ import annotations

import contextlib
import importlib.util
import io
import os
import sys
from typing import Any

import numpy as np

from freqcache_nav.errors import NavError
from freqcache_nav.task import FORWARD, FORWARD_STEP, LEFT, RIGHT, TURN_STEP, Episode

OBS_SIZE = 168  # pixels, square: 6 x 6 merged Qwen2.5-VL tokens per frame
TOKEN_GRID = (OBS_SIZE // 28, OBS_SIZE // 28)  # (rows, cols) of those tokens
OBJECT_SIZE = 0.6  # metres

_WORLD: NavWorld | None = None


# Set to 1 to make rendering unavailable (tests then skip what needs it; `freqcache eval` fails).
NO_RENDER_VAR = "FREQCACHE_NO_RENDER"


def _miniworld() -> Any:
    if os.environ.get(NO_RENDER_VAR) == "1":
        raise NavError(f"rendering is switched off ({NO_RENDER_VAR}=1)")
    os.environ.setdefault("PYGLET_HEADLESS", "True")  # read by pyglet when it is first imported
    _load_triton_first()
    try:
        import miniworld.entity
        import miniworld.miniworld
        import miniworld.params
    except ImportError as error:
        raise NavError(f"the navigation task needs MiniWorld: pip install -e '.[sim]' ({error})") from error
    except Exception as error:  # pyglet raises its own errors when no EGL display can be opened
        raise NavError(
            "MiniWorld cannot open a headless OpenGL context; install libegl1 libegl-mesa0 libgl1-mesa-dri "
            f"libgles2 ({type(error).__name__}: {error})"
        ) from error
    return miniworld


def _load_triton_first() -> None:
    """Load triton's native library (where it is installed) before MiniWorld opens Mesa's EGL:
    loaded after it, libtriton crashes the process (SIGSEGV) when torch imports it as a model
    loads. ``import freqcache_hf`` no longer imports torch first, so the order is kept here."""
    if importlib.util.find_spec("triton") is not None:
        with contextlib.suppress(ImportError, OSError):  # a triton without its library: nothing to order
            import triton._C.libtriton  # noqa: F401


def _params(mw: Any) -> Any:
    params = mw.params.DEFAULT_PARAMS.no_random()
    params.set("forward_step", FORWARD_STEP)
    params.set("forward_drift", 0.0)
    params.set("turn_step", TURN_STEP)
    params.set("cam_height", 1.2)
    params.set("cam_pitch", -20.0)
    params.set("cam_fov_y", 70.0)
    params.set("cam_fwd_disp", 0.0)
    return params


def _env_class(mw: Any) -> type:
    entity = mw.entity

    class _Env(mw.miniworld.MiniWorldEnv):
        episode: Episode | None = None

        def _gen_world(self) -> None:
            ep = self.episode
            if ep is None:  # MiniWorldEnv.__init__ resets once before any episode is set
                self.add_rect_room(min_x=0, max_x=5, min_z=0, max_z=5)
                self.place_agent(pos=np.array([2.5, 0.0, 2.5]), dir=0.0)
                return
            self.add_rect_room(min_x=0, max_x=ep.width, min_z=0, max_z=ep.depth)
            makers = {
                "box": lambda c: entity.Box(color=c, size=OBJECT_SIZE),
                "ball": lambda c: entity.Ball(color=c, size=OBJECT_SIZE),
                "key": lambda c: entity.Key(color=c),
            }
            for obj in ep.objects:
                self.place_entity(makers[obj.kind](obj.colour), pos=np.array([obj.x, 0.0, obj.z]), dir=0.0)
            x, z, direction = ep.start
            self.place_agent(pos=np.array([x, 0.0, z]), dir=direction)

    return _Env


class NavWorld:
    """The process's MiniWorld environment (see the module docstring); get it with ``world()``."""

    def __init__(self, size: int = OBS_SIZE) -> None:
        mw = _miniworld()
        self.size = size
        self.objects: list[Any] = []  # the episode's objects as MiniWorld entities, set by reset
        printed = io.StringIO()
        try:
            # MiniWorld prints on stdout, which belongs to the data; its note that Mesa's EGL takes
            # 4 multisamples rather than 8 comes with every start and says nothing to a user.
            with contextlib.redirect_stdout(printed):
                self.env = _env_class(mw)(
                    max_episode_steps=10**9, params=_params(mw), obs_width=size, obs_height=size, domain_rand=False
                )
        except Exception as error:  # no EGL device, or pyglet imported before PYGLET_HEADLESS was set
            raise NavError(
                f"MiniWorld could not open a headless OpenGL context ({type(error).__name__}: {error}); it needs "
                "libegl1 libegl-mesa0 libgl1-mesa-dri libgles2 and PYGLET_HEADLESS=True before pyglet is imported"
            ) from error
        finally:
            for line in printed.getvalue().splitlines():
                if not line.startswith("Falling back to num_samples="):
                    print(line, file=sys.stderr)

    def reset(self, episode: Episode) -> np.ndarray:
        """Build ``episode``'s room and return the first view, ``(size, size, 3)`` uint8."""
        self.env.episode = episode
        obs, _ = self.env.reset(seed=episode.seed)
        self.objects = [ent for ent in self.env.entities if ent is not self.env.agent]  # episode.objects' order
        assert len(self.objects) == len(episode.objects), "MiniWorld placed other entities than the episode's"
        return obs

    def step(self, action: int) -> np.ndarray:
        """Carry out a motion action (forward, left or right) and return the new view."""
        env = self.env
        if action == FORWARD:
            env.move_agent(FORWARD_STEP, 0.0)
        elif action in (LEFT, RIGHT):
            env.turn_agent(TURN_STEP if action == LEFT else -TURN_STEP)
        else:
            raise ValueError(f"not a motion action: {action}")
        return env.render_obs()

    def view_towards(self, direction: float) -> np.ndarray:
        """The view from the agent's position at heading ``direction`` (radians); the agent keeps
        its own heading (training renders the turns the expert did not take)."""
        agent = self.env.agent
        own = agent.dir
        agent.dir = direction
        try:
            return self.env.render_obs()
        finally:
            agent.dir = own

    def view_without(self, index: int, direction: float) -> np.ndarray:
        """The view at heading ``direction`` with object ``index`` of the episode left out: the
        pixels where it differs from the full view are the ones showing that object, occlusion
        included (training's goal maps)."""
        entities = self.env.entities
        hidden = self.objects[index]
        place = entities.index(hidden)
        entities.pop(place)
        try:
            return self.view_towards(direction)
        finally:
            entities.insert(place, hidden)

    @property
    def pose(self) -> tuple[float, float, float]:
        """The agent's (x, z, direction)."""
        agent = self.env.agent
        return float(agent.pos[0]), float(agent.pos[2]), float(agent.dir)


def world(size: int = OBS_SIZE) -> NavWorld:
    """This process's one ``NavWorld`` (created on first use)."""
    global _WORLD
    if _WORLD is None:
        _WORLD = NavWorld(size)
    elif _WORLD.size != size:
        raise NavError(f"this process's MiniWorld renders {_WORLD.size} px views, not {size}")
    return _WORLD
