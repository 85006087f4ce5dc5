"""Headless MuJoCo rendering: the ``MUJOCO_GL`` default, a GL probe, camera and image-size checks, and the
checks and ``gym.make`` the suite factories share.

Rendering is most of a pixel env step's cost on CPU (docs/recipe.md, Headless rendering), and it is the part
that fails on a fresh headless machine. MuJoCo and dm_control read ``MUJOCO_GL`` once, when their
GL modules are imported, so the default has to be in place before that import: the suite
factories call :func:`configure_mujoco_gl` before they import their simulator, and
``import sb3_vsimba`` calls it too, so that user code importing MuJoCo afterwards gets it as well.
"""

import gc
import os
import sys
import traceback
import warnings
from collections.abc import Sequence
from typing import Any

import gymnasium as gym

#: Modules that read ``MUJOCO_GL`` (or ``PYOPENGL_PLATFORM``) at import time.
_GL_MODULES = ("mujoco.gl_context", "dm_control._render", "OpenGL")

#: Debian packages each backend needs, named in :class:`RenderingUnavailableError`.
DEBIAN_PACKAGES = {
    "egl": "libegl1 libegl-mesa0 libgl1-mesa-dri libopengl0",
    "osmesa": "libosmesa6",
}

_probe_result: str | None = None


class RenderingUnavailableError(RuntimeError):
    """No OpenGL backend can render offscreen in this process."""


def configure_mujoco_gl() -> str | None:
    """Default ``MUJOCO_GL`` to ``egl`` when it is unset and there is no display.

    A value the user set is left alone (a stale, conflicting ``PYOPENGL_PLATFORM`` is made to follow
    it), and so is a machine with a display (where MuJoCo's GLFW default works). Setting it after
    MuJoCo or dm_control loaded its GL module would have no effect, so that case warns instead of
    pretending.

    :return: the value of ``MUJOCO_GL`` now in effect (``None`` when it stays unset)
    """
    if "MUJOCO_GL" in os.environ:
        _align_pyopengl_platform(os.environ["MUJOCO_GL"].lower().strip())
        return os.environ["MUJOCO_GL"]
    if os.environ.get("DISPLAY") or os.environ.get("WAYLAND_DISPLAY"):
        return None
    loaded = [name for name in _GL_MODULES if name in sys.modules]
    if loaded:
        warnings.warn(
            f"MUJOCO_GL is unset and there is no display, but {', '.join(loaded)} was imported before "
            "sb3_vsimba, so MUJOCO_GL=egl can no longer take effect. Import sb3_vsimba first, or run "
            "with MUJOCO_GL=egl set in the environment.",
            stacklevel=2,
        )
        return None
    os.environ["MUJOCO_GL"] = "egl"
    return "egl"


def _align_pyopengl_platform(backend: str) -> None:
    """Make a stale ``PYOPENGL_PLATFORM`` follow ``MUJOCO_GL`` for the headless backends.

    MuJoCo's EGL and OSMesa modules set ``PYOPENGL_PLATFORM`` in ``os.environ`` when they load, so
    a child process started from a process that rendered with EGL inherits
    ``PYOPENGL_PLATFORM=egl``; with ``MUJOCO_GL=osmesa`` MuJoCo then refuses to start. ``MUJOCO_GL``
    is the documented switch, so it wins, with a warning, as long as PyOpenGL is not loaded yet.
    """
    platform = os.environ.get("PYOPENGL_PLATFORM", "").strip()
    if backend not in DEBIAN_PACKAGES or not platform or platform.lower() == backend:
        return
    if "OpenGL" in sys.modules:
        return  # too late to change; check_rendering names the conflict if rendering fails
    warnings.warn(
        f"PYOPENGL_PLATFORM={platform} conflicts with MUJOCO_GL={backend}; using PYOPENGL_PLATFORM={backend}. "
        "Unset PYOPENGL_PLATFORM (or set it to the same backend) to silence this warning.",
        stacklevel=3,
    )
    os.environ["PYOPENGL_PLATFORM"] = backend


def _install_hint(backend: str) -> str:
    platform = os.environ.get("PYOPENGL_PLATFORM", "").strip()
    if backend in DEBIAN_PACKAGES and platform and platform.lower() != backend:
        return (
            f"PYOPENGL_PLATFORM={platform} is set and conflicts with MUJOCO_GL={backend}: unset PYOPENGL_PLATFORM "
            f"(or set it to {backend}) before Python starts."
        )
    if backend in DEBIAN_PACKAGES:
        return f"On Debian/Ubuntu: `apt-get install {DEBIAN_PACKAGES[backend]}`."
    return (
        f"MUJOCO_GL={backend or '(unset)'} needs a display; on a headless machine set MUJOCO_GL=egl "
        f"(Debian/Ubuntu: `apt-get install {DEBIAN_PACKAGES['egl']}`) or MUJOCO_GL=osmesa "
        f"(`apt-get install {DEBIAN_PACKAGES['osmesa']}`)."
    )


def _drop_half_built(error: BaseException) -> None:
    """Free the objects of a failed probe now, without their ``__del__`` errors.

    A ``mujoco.Renderer`` or ``GLContext`` whose ``__init__`` failed is kept alive by the traceback's frames, and its
    ``__del__`` fails on attributes ``__init__`` never set ("Exception ignored in ... __del__" at exit). The traceback
    keeps its lines (``--debug`` shows them); only the frames' local variables go.
    """
    hook = sys.unraisablehook
    sys.unraisablehook = lambda unraisable: None
    try:
        traceback.clear_frames(error.__traceback__)
        gc.collect()
    finally:
        sys.unraisablehook = hook


def check_rendering() -> str:
    """Render one frame of an empty MuJoCo model to prove that offscreen GL works here.

    The probe runs once per process (a few hundred milliseconds). A failure is reported with the
    Debian packages the selected backend needs, instead of the backend's own error (for example
    ``AttributeError: 'NoneType' object has no attribute 'glGetError'`` when osmesa is missing).

    :return: the backend that rendered (the value of ``MUJOCO_GL``, ``""`` for MuJoCo's default)
    :raises RenderingUnavailableError: when no frame can be rendered
    """
    global _probe_result
    if _probe_result is not None:
        return _probe_result
    configure_mujoco_gl()
    backend = os.environ.get("MUJOCO_GL", "").lower().strip()
    try:
        import mujoco

        model = mujoco.MjModel.from_xml_string("<mujoco/>")
        with warnings.catch_warnings():
            warnings.filterwarnings("ignore", module="glfw")  # GLFW warns its failures too; the error below says it
            renderer = mujoco.Renderer(model, height=8, width=8)
        try:
            renderer.update_scene(mujoco.MjData(model))
            renderer.render()
        finally:
            renderer.close()
    # The probe is the only thing in this block, so any failure in it is a GL failure; backends
    # raise ImportError, AttributeError, RuntimeError, mujoco.FatalError or OpenGL errors.
    except Exception as error:
        _drop_half_built(error)
        raise RenderingUnavailableError(
            f"MuJoCo cannot render offscreen with MUJOCO_GL={backend or '(unset)'}: "
            f"{type(error).__name__}: {error}. {_install_hint(backend)}"
        ) from error
    _probe_result = backend
    return backend


def check_image_size(image_size: int, max_width: int | None = None, max_height: int | None = None) -> int:
    """Validate a square frame size.

    :param image_size: frame height and width in pixels (the paper uses 84)
    :param max_width: the model's offscreen framebuffer width, when the renderer cannot grow it
    :param max_height: the model's offscreen framebuffer height, likewise
    :return: ``image_size`` as an ``int``
    """
    if isinstance(image_size, bool) or not isinstance(image_size, int) or image_size < 1:
        raise ValueError(f"image_size must be a positive int (frames are square, e.g. 84), got {image_size!r}")
    if (max_width is not None and image_size > max_width) or (max_height is not None and image_size > max_height):
        raise ValueError(
            f"image_size={image_size} is larger than this model's offscreen framebuffer "
            f"({max_width}x{max_height}); use image_size <= {min(max_width or image_size, max_height or image_size)}"
        )
    return image_size


def resolve_camera(camera: int | str, camera_names: Sequence[str]) -> int:
    """Turn a camera name or id into a model camera id, or explain which cameras exist.

    :param camera: a camera name, a camera id in ``[0, len(camera_names))``, or -1 for MuJoCo's
        free camera
    :param camera_names: the model's camera names, in id order
    :return: the camera id
    """
    available = ", ".join(f"{index}: {name!r}" for index, name in enumerate(camera_names))
    if isinstance(camera, str):
        if camera in camera_names:
            return list(camera_names).index(camera)
        raise ValueError(f"Unknown camera {camera!r}; this model has cameras {{{available}}} (or -1, the free camera)")
    if isinstance(camera, bool) or not isinstance(camera, int) or not -1 <= camera < len(camera_names):
        raise ValueError(
            f"Camera id {camera!r} is out of range; this model has cameras {{{available}}} (or -1, the free camera)"
        )
    return camera


def disable_shadows(model: Any) -> None:
    """Turn shadows off for renderers created after this call: faster on CPU, different images.

    MuJoCo sizes the shadow map when a rendering context is made, so this only affects contexts
    made later; the suite factories call it before the first render.

    :param model: a ``mujoco.MjModel`` (or dm_control's wrapper of one)
    """
    model.vis.quality.shadowsize = 0


def check_render_mode(render_mode: str | None) -> None:
    """Pixel envs take their observations from ``render()``, so they render with ``"rgb_array"`` only.

    :param render_mode: a suite factory's ``render_mode`` (``None`` means ``"rgb_array"``)
    """
    if render_mode not in (None, "rgb_array"):
        raise ValueError(f"Pixel envs render with render_mode='rgb_array', got {render_mode!r}")


def make_mujoco_pixel_env(
    env_id: str, image_size: int, camera: int | str, shadows: bool, **make_kwargs: Any
) -> tuple[gym.Env, int]:
    """``gym.make`` a gymnasium ``MujocoEnv`` (Adroit, Meta-World) that renders ``image_size`` square frames from
    ``camera``, after checking that offscreen GL works and that the size is valid.

    :param env_id: the gymnasium id
    :param image_size: frame height and width (gymnasium's ``MujocoEnv`` sizes the framebuffer to the frame)
    :param camera: camera name or id, checked against the model's cameras
    :param shadows: ``False`` turns shadows off (:func:`disable_shadows`)
    :param make_kwargs: the env's own keyword arguments
    :return: the env and the id of its camera
    """
    check_rendering()
    check_image_size(image_size)
    camera_kwarg = {"camera_name": camera} if isinstance(camera, str) else {"camera_id": camera}
    env = gym.make(
        env_id,
        render_mode="rgb_array",
        width=image_size,
        height=image_size,
        disable_env_checker=True,
        **camera_kwarg,
        **make_kwargs,
    )
    model = env.unwrapped.model
    try:
        camera_id = resolve_camera(camera, [model.camera(index).name for index in range(model.ncam)])
    except ValueError:
        env.close()
        raise
    if not shadows:
        disable_shadows(model)
    return env, camera_id
