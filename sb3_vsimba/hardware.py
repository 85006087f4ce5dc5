"""The machine a run trains on, written into its folder (``<run>/hardware.json``) when ``sb3-vsimba train`` starts.

Wall-clock figures mean nothing without the machine that made them: the paper's 4.8 h per 1M env steps is for
one RTX 3090. :func:`collect_hardware` describes the torch device (``cpu`` or ``cuda:N``) and its model (the GPU's
name and memory, or the CPU's model), the logical CPUs and the share of them the process may use (its affinity and
torch's intra-op threads), the total RAM, the CUDA, cuDNN and library versions, Python and the OS.
:func:`record_hardware` appends that description to the run folder's file as one *segment* per start of training,
with the agent step it starts at, so a run resumed on another machine (``train --resume``) says where each part
ran. :func:`read_hardware` reads the segments back (``sb3-vsimba report`` names them in its compute table), and
:func:`describe_hardware` gives a segment's one-line summary.

Written here because neither SB3 nor rl-zoo3 record more than the device type (SB3's ``Using cuda device``;
``stable_baselines3.common.utils.get_system_info`` names the OS, Python and a few library versions, not the
hardware). Only the standard library is imported at module level: torch is imported when a description is made.
"""

import importlib.metadata
import json
import os
import platform
import subprocess
import sys
import time
import warnings
from pathlib import Path
from typing import Any

from sb3_vsimba.version import __version__

#: The file in a run folder (``<log-folder>/<algo>/<env>_<n>/``, beside ``evaluations.npz``) that holds its hardware.
HARDWARE_FILE = "hardware.json"

#: The distributions whose versions a description records (``sb3-vsimba`` from :mod:`sb3_vsimba.version`).
DISTRIBUTIONS: tuple[str, ...] = ("torch", "stable-baselines3", "gymnasium", "mujoco", "rl_zoo3", "numpy")

_GIB = 1024**3


def cpu_model() -> str:
    """The CPU's model name: ``/proc/cpuinfo``'s ``model name`` on Linux, ``sysctl`` on macOS, else ``platform``'s.

    :return: e.g. ``"AMD EPYC 7R13 Processor"``; the machine type (``"x86_64"``) when nothing names the model
    """
    try:
        with open("/proc/cpuinfo") as file:
            for line in file:
                key, _, value = line.partition(":")
                if key.strip() in ("model name", "Model") and value.strip():
                    return value.strip()
    except OSError:
        pass
    if sys.platform == "darwin":
        try:
            brand = subprocess.run(
                ["sysctl", "-n", "machdep.cpu.brand_string"], capture_output=True, text=True, timeout=5, check=True
            ).stdout.strip()
            if brand:
                return brand
        except (OSError, subprocess.SubprocessError):
            pass
    return platform.processor() or platform.machine() or "unknown"


def total_memory() -> int | None:
    """The machine's RAM in bytes (``None`` where the OS does not say)."""
    try:
        return os.sysconf("SC_PAGE_SIZE") * os.sysconf("SC_PHYS_PAGES")
    except (AttributeError, ValueError, OSError):
        return None


def usable_cpus() -> int | None:
    """The logical CPUs this process may run on (its affinity mask; ``None`` where the OS has none, e.g. macOS)."""
    try:
        return len(os.sched_getaffinity(0))
    except (AttributeError, OSError):
        return None


def _version(distribution: str) -> str | None:
    try:
        return importlib.metadata.version(distribution)
    except importlib.metadata.PackageNotFoundError:
        return None


def collect_hardware(device: Any = None) -> dict[str, Any]:
    """A JSON-able description of the machine and the torch device a run trains on.

    :param device: the torch device (``"cpu"``, ``"cuda"``, ``"cuda:1"``, a ``torch.device``; ``None``: the one
        SB3's ``"auto"`` picks); ``"cuda"`` without an index is the current CUDA device
    :return: ``device`` (``"cpu"``, ``"cuda:N"``), ``device_name`` (the GPU's name, else the CPU's model),
        ``gpu`` (name, memory in bytes, compute capability, multiprocessors, visible GPUs; ``None`` off CUDA),
        ``cpu`` (model, logical CPUs, those the process may use, torch threads), ``memory_bytes`` (RAM),
        ``cuda``, ``cudnn``, ``hip`` (``None`` when torch lacks them), ``versions`` (Python, sb3-vsimba and
        :data:`DISTRIBUTIONS`), ``os``, ``host`` and ``recorded_at`` (UTC, ISO 8601)
    """
    import torch as th

    if device is None:
        device = "cuda" if th.cuda.is_available() else "cpu"
    device = th.device(device)
    gpu = None
    if device.type == "cuda":
        index = th.cuda.current_device() if device.index is None else device.index
        device = th.device("cuda", index)
        properties = th.cuda.get_device_properties(index)
        gpu = {
            "name": th.cuda.get_device_name(index),
            "memory_bytes": int(properties.total_memory),
            "capability": f"{properties.major}.{properties.minor}",
            "multiprocessors": int(properties.multi_processor_count),
            "visible_gpus": th.cuda.device_count(),
        }
    cpu = {
        "model": cpu_model(),
        "logical_cpus": os.cpu_count(),
        "usable_cpus": usable_cpus(),
        "torch_threads": th.get_num_threads(),
    }
    cudnn = th.backends.cudnn.version() if th.backends.cudnn.is_available() else None
    versions = {"python": platform.python_version(), "sb3-vsimba": __version__}
    versions.update({name: _version(name) for name in DISTRIBUTIONS})
    return {
        "device": str(device),
        "device_name": gpu["name"] if gpu else cpu["model"],
        "gpu": gpu,
        "cpu": cpu,
        "memory_bytes": total_memory(),
        "cuda": th.version.cuda,
        "cudnn": cudnn,
        "hip": getattr(th.version, "hip", None),
        "versions": versions,
        "os": platform.platform(),
        "host": platform.node(),
        "recorded_at": time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime()),
    }


def read_hardware(run_dir: str | Path) -> list[dict[str, Any]]:
    """The hardware segments of a run, oldest first (``[]`` when the run has no readable :data:`HARDWARE_FILE`).

    :param run_dir: the run folder (``<log-folder>/<algo>/<env>_<n>``)
    :return: one description per start of training, each with ``num_timesteps``, the agent step it started at
    """
    try:
        segments = json.loads((Path(run_dir) / HARDWARE_FILE).read_text())["segments"]
    except (OSError, ValueError, KeyError, TypeError):
        return []
    return [segment for segment in segments if isinstance(segment, dict)] if isinstance(segments, list) else []


def record_hardware(run_dir: str | Path, device: Any = None, num_timesteps: int = 0) -> dict[str, Any]:
    """Append the hardware that trains now to ``run_dir/hardware.json`` (created with its folder if missing).

    ``sb3-vsimba train`` calls it as training starts, and again from a resumed run, which keeps the earlier
    segments. Call it the same way around your own ``learn()``::

        record_hardware(model.logger.get_dir() or "runs/mine", model.device, model.num_timesteps)

    The file is written atomically (a reader never sees half of it). A file that cannot be read is replaced after a
    warning that names it: a missing description must not stop a training run.

    :param run_dir: the run folder
    :param device: the torch device of the model (``model.device``); ``None``: SB3's ``"auto"``
    :param num_timesteps: the agent step this segment of training starts at (``model.num_timesteps``)
    :return: the segment written
    """
    path = Path(run_dir) / HARDWARE_FILE
    segments = read_hardware(run_dir)
    if path.exists() and not segments:
        warnings.warn(f"{path} could not be read as a hardware record: starting it afresh", stacklevel=2)
    segment = {"num_timesteps": int(num_timesteps), **collect_hardware(device)}
    path.parent.mkdir(parents=True, exist_ok=True)
    temporary = path.with_name(f".{path.name}.{os.getpid()}.tmp")
    temporary.write_text(json.dumps({"segments": [*segments, segment]}, indent=1) + "\n")
    os.replace(temporary, path)
    return segment


def cudnn_text(version: int | None) -> str | None:
    """cuDNN's version number as text: ``90100`` -> ``"9.1.0"`` (cuDNN 9's scheme), ``8902`` -> ``"8.9.2"``."""
    if version is None:
        return None
    major, rest = divmod(version, 10000) if version >= 10000 else divmod(version, 1000)
    return f"{major}.{rest // 100}.{rest % 100}"


def describe_hardware(segment: dict[str, Any]) -> list[str]:
    """A segment as short lines: the device and its model, the CPU and its share, RAM, the software versions.

    :param segment: one entry of :func:`read_hardware`
    :return: ``["cuda:0 <GPU name> (<memory> GiB)", "<CPU model>: <usable> of <logical> CPUs, <n> torch threads",
        "RAM <size> GiB", "torch <version>, CUDA <version>, cuDNN <version>"]`` (the share reads ``"<logical>
        CPUs"`` when the process may use them all); on the CPU the model is in the first line: ``["cpu <CPU model>",
        "<usable> of <logical> CPUs, <n> torch threads", ...]``
    """
    gpu, cpu = segment.get("gpu"), segment.get("cpu") or {}
    device = str(segment.get("device", "unknown"))
    if gpu:
        lines = [f"{device} {gpu.get('name', 'unknown GPU')} ({gpu.get('memory_bytes', 0) / _GIB:.1f} GiB)"]
    else:
        lines = [f"{device} {cpu.get('model', 'unknown CPU')}"]
    share = []
    if cpu.get("usable_cpus") is not None and cpu.get("usable_cpus") != cpu.get("logical_cpus"):
        share.append(f"{cpu['usable_cpus']} of {cpu.get('logical_cpus')} CPUs")
    else:
        share.append(f"{cpu.get('logical_cpus')} CPUs")
    if cpu.get("torch_threads") is not None:
        threads = cpu["torch_threads"]
        share.append(f"{threads} torch thread{'' if threads == 1 else 's'}")
    lines.append(f"{cpu.get('model', 'unknown CPU')}: {', '.join(share)}" if gpu else ", ".join(share))
    if segment.get("memory_bytes"):
        lines.append(f"RAM {segment['memory_bytes'] / _GIB:.1f} GiB")
    versions = segment.get("versions") or {}
    software = [f"sb3-vsimba {versions.get('sb3-vsimba') or 'unknown'}", f"torch {versions.get('torch') or 'unknown'}"]
    if segment.get("cuda"):
        software.append(f"CUDA {segment['cuda']}")
    if segment.get("hip"):
        software.append(f"HIP {segment['hip']}")
    if (cudnn := cudnn_text(segment.get("cudnn"))) is not None:
        software.append(f"cuDNN {cudnn}")
    lines.append(", ".join(software))
    return lines
