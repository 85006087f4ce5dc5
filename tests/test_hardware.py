"""sb3_vsimba.hardware against what the machine says by other means (``/proc``, ``os``, torch, each package's own
``__version__``); the file a real ``sb3-vsimba train`` run writes, the segment its ``--resume`` appends, and both
read back into ``sb3-vsimba report``'s compute table."""

import ast
import json
import os
import platform
import re
import shutil
import socket
import subprocess
import sys
from pathlib import Path
from types import SimpleNamespace

import gymnasium
import mujoco
import numpy as np
import pytest
import stable_baselines3
import torch as th

import sb3_vsimba
from sb3_vsimba import hardware
from sb3_vsimba.hardware import (
    HARDWARE_FILE,
    collect_hardware,
    cudnn_text,
    describe_hardware,
    read_hardware,
    record_hardware,
)
from sb3_vsimba.report import report_sweep
from sb3_vsimba.train import train

GIB = 1024**3
TINY_POLICY = dict(critic_hidden_dim=32, critic_num_blocks=1, actor_hidden_dim=16, action_embed_dim=16)


def proc_cpu_model() -> str | None:
    """The first ``model name`` of ``/proc/cpuinfo`` (``None`` off Linux x86)."""
    try:
        match = re.search(r"^model name\s*:\s*(.+?)\s*$", Path("/proc/cpuinfo").read_text(), re.MULTILINE)
    except OSError:
        return None
    return match.group(1) if match else None


def proc_total_memory() -> int | None:
    """``MemTotal`` of ``/proc/meminfo`` in bytes."""
    try:
        match = re.search(r"^MemTotal:\s+(\d+) kB$", Path("/proc/meminfo").read_text(), re.MULTILINE)
    except OSError:
        return None
    return int(match.group(1)) * 1024 if match else None


def test_collect_hardware_on_this_cpu(one_torch_thread):
    segment = collect_hardware("cpu")
    json.loads(json.dumps(segment))  # JSON-able as it is
    assert segment["device"] == "cpu" and segment["gpu"] is None
    model = proc_cpu_model()
    if model is not None:
        assert segment["device_name"] == segment["cpu"]["model"] == model
    usable = len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else None
    assert segment["cpu"] == {"model": segment["device_name"], "logical_cpus": os.cpu_count(), "usable_cpus": usable,
                              "torch_threads": 1}  # fmt: skip
    if (memory := proc_total_memory()) is not None:
        assert segment["memory_bytes"] == memory
    assert segment["cuda"] == th.version.cuda
    assert segment["cudnn"] == (th.backends.cudnn.version() if th.backends.cudnn.is_available() else None)
    versions = segment["versions"]
    assert versions["python"] == ".".join(map(str, sys.version_info[:3]))
    assert versions["torch"] == th.__version__ and versions["stable-baselines3"] == stable_baselines3.__version__
    assert versions["gymnasium"] == gymnasium.__version__ and versions["mujoco"] == mujoco.__version__
    assert versions["numpy"] == np.__version__ and versions["sb3-vsimba"] == sb3_vsimba.__version__
    assert segment["os"] == platform.platform() and segment["host"] == socket.gethostname()
    assert re.fullmatch(r"\d{4}-\d\d-\d\dT\d\d:\d\d:\d\dZ", segment["recorded_at"])
    software = f"sb3-vsimba {sb3_vsimba.__version__}, torch {th.__version__}" + (
        f", CUDA {th.version.cuda}" if th.version.cuda else ""
    )
    cpus = f"{os.cpu_count()} CPUs" if usable in (None, os.cpu_count()) else f"{usable} of {os.cpu_count()} CPUs"
    assert describe_hardware(segment)[:2] == [f"cpu {segment['device_name']}", f"{cpus}, 1 torch thread"]
    assert describe_hardware(segment)[-1].startswith(software)
    assert describe_hardware(segment)[2] == f"RAM {segment['memory_bytes'] / GIB:.1f} GiB"


def test_a_cuda_device_is_named_by_its_index(monkeypatch):
    """``"cuda"`` is the current device, ``"cuda:N"`` device N: each asked for its own name and properties (torch's
    CUDA calls replaced, as no GPU is at hand; ``test_on_a_real_gpu`` checks them where one is)."""
    names = {0: "NVIDIA A100-SXM4-80GB", 1: "NVIDIA H100 80GB HBM3"}
    properties = {
        0: SimpleNamespace(total_memory=80 * GIB, major=8, minor=0, multi_processor_count=108),
        1: SimpleNamespace(total_memory=int(79.1 * GIB), major=9, minor=0, multi_processor_count=132),
    }
    monkeypatch.setattr(th.cuda, "current_device", lambda: 1)
    monkeypatch.setattr(th.cuda, "device_count", lambda: 2)
    monkeypatch.setattr(th.cuda, "get_device_name", names.__getitem__)
    monkeypatch.setattr(th.cuda, "get_device_properties", properties.__getitem__)
    monkeypatch.setattr(th.backends.cudnn, "is_available", lambda: True)
    monkeypatch.setattr(th.backends.cudnn, "version", lambda: 90100)
    monkeypatch.setattr(th.version, "cuda", "12.4")
    current = collect_hardware("cuda")
    assert (current["device"], current["device_name"]) == ("cuda:1", names[1])
    assert current["gpu"] == {"name": names[1], "memory_bytes": int(79.1 * GIB), "capability": "9.0",
                              "multiprocessors": 132, "visible_gpus": 2}  # fmt: skip
    first = collect_hardware(th.device("cuda:0"))
    assert (first["device"], first["gpu"]["name"], first["gpu"]["capability"]) == ("cuda:0", names[0], "8.0")
    lines = describe_hardware(current)
    assert lines[0] == f"cuda:1 {names[1]} (79.1 GiB)"
    assert lines[1].startswith(f"{current['cpu']['model']}: ")  # the GPU's line names the device, this the CPU
    assert lines[-1] == f"sb3-vsimba {sb3_vsimba.__version__}, torch {th.__version__}, CUDA 12.4, cuDNN 9.1.0"


@pytest.mark.skipif(not th.cuda.is_available() or shutil.which("nvidia-smi") is None, reason="needs a CUDA GPU")
def test_on_a_real_gpu():
    """The GPU's name and memory as ``nvidia-smi`` reports them."""
    index = th.cuda.current_device()
    query = ["nvidia-smi", f"--id={index}", "--query-gpu=name,memory.total", "--format=csv,noheader,nounits"]
    name, memory_mib = subprocess.run(query, capture_output=True, text=True, check=True).stdout.strip().split(", ")
    segment = collect_hardware("cuda")
    assert segment["device"] == f"cuda:{index}" and segment["device_name"] == name == segment["gpu"]["name"]
    assert segment["gpu"]["memory_bytes"] / 2**20 == pytest.approx(float(memory_mib), rel=0.02)
    assert segment["cuda"] == th.version.cuda and segment["cudnn"] == th.backends.cudnn.version()
    print(json.dumps(segment, indent=1), describe_hardware(segment), sep="\n")


def test_record_appends_one_segment_per_start(tmp_path):
    run = tmp_path / "logs" / "vsimba_sac" / "env_1"  # created
    assert read_hardware(run) == []
    first = record_hardware(run, "cpu", 0)
    assert json.loads((run / HARDWARE_FILE).read_text()) == {"segments": [first]}
    assert first["num_timesteps"] == 0 and first["device"] == "cpu"
    second = record_hardware(run, "cpu", 250_000)
    assert read_hardware(run) == [first, second] and second["num_timesteps"] == 250_000
    assert [path.name for path in run.iterdir()] == [HARDWARE_FILE]  # no temporary file left
    (run / HARDWARE_FILE).write_text('{"segments": [')  # a torn or foreign file
    with pytest.warns(UserWarning, match=r"hardware\.json could not be read as a hardware record"):
        third = record_hardware(run, "cpu", 500_000)
    assert read_hardware(run) == [third]


def test_cudnn_version_numbers():
    assert [cudnn_text(v) for v in (90100, 90501, 8902, 8700, None)] == ["9.1.0", "9.5.1", "8.9.2", "8.7.0", None]


def test_the_module_imports_only_the_standard_library():
    """Collecting is cheap to import: torch only inside :func:`collect_hardware`."""
    tree = ast.parse(Path(hardware.__file__).read_text())
    top = set()
    for node in tree.body:
        if isinstance(node, ast.Import):
            top |= {alias.name.split(".")[0] for alias in node.names}
        elif isinstance(node, ast.ImportFrom):
            top.add(node.module.split(".")[0])
    assert top - {"sb3_vsimba"} <= set(sys.stdlib_module_names), top


@pytest.mark.timeout(300)
def test_train_records_its_hardware_and_a_resume_appends_a_segment(tmp_path, one_torch_thread):
    """A real ``sb3-vsimba train`` run (random actions: no update before 1000 steps) with a checkpoint at 125
    agent steps, resumed from it: one segment per start, at the steps the resumed run's monitor folder names; then
    ``sb3-vsimba report`` names the machine in its compute table."""
    logs = tmp_path / "logs"
    argv = ["--env", "vsimba/dmc-cartpole-balance-v0", "-f", str(logs), "--seed", "0", "--eval-freq", "250",
            "--eval-episodes", "1", "--num-threads", "1", "--env-kwargs", "action_repeat:8", "image_size:32",
            "--checkpoint-freq", "100", "-n", "250", "--hyperparams", "buffer_size:300", "learning_starts:1000",
            "batch_size:8", f"policy_kwargs:dict(**{TINY_POLICY})"]  # fmt: skip
    train(argv)
    run = logs / "vsimba_sac" / "vsimba-dmc-cartpole-balance-v0_1"
    (first,) = read_hardware(run)
    expected = collect_hardware("cpu")
    volatile = ("recorded_at", "num_timesteps")
    assert first["num_timesteps"] == 0
    assert {k: v for k, v in first.items() if k not in volatile} == {
        k: v for k, v in expected.items() if k not in volatile
    }
    train([*argv, "--resume", str(run)])  # from the checkpoint at the first episode end, 125 agent steps
    assert not (logs / "vsimba_sac" / "vsimba-dmc-cartpole-balance-v0_2").exists()
    segments = read_hardware(run)
    assert segments[0] == first and [segment["num_timesteps"] for segment in segments] == [0, 125]
    assert (run / "monitor_resumed_at_125").is_dir()

    markdown = report_sweep(logs, tmp_path / "report", reps=10)[0].read_text()
    rows = [line for line in markdown[markdown.index("## Compute") :].splitlines() if line.startswith("| V-Simba |")]
    assert len(rows) == 1  # both segments on this machine: one group
    cells = [cell.strip() for cell in rows[0].split("|")[1:-1]]
    lines = describe_hardware(expected)
    assert cells[1:4] == [lines[0], "<br>".join([*lines[1:], f"host {socket.gethostname()}"]), "1"]
