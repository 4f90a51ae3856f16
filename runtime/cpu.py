"""The CPU this process runs on, in the terms that decide a model's speed here (torch-free)."""

from __future__ import annotations

import os
import platform


def cpu_model() -> str:
    try:
        with open("/proc/cpuinfo") as f:
            for line in f:
                if line.startswith("model name"):
                    return line.split(":", 1)[1].strip()
    except OSError:
        pass
    return platform.processor() or "unknown"


# The instruction-set features that decide a CPU's speed here: float32 vectors (avx2, avx512f), int8 dot
# products (avx512_vnni, avx_vnni), native bfloat16 (avx512_bf16, AMX) and their ARM equivalents.
SPEED_FEATURES = ("avx2", "avx512f", "avx512_vnni", "avx_vnni", "avx512_bf16", "amx_tile", "amx_bf16", "amx_int8",
                  "asimd", "asimddp", "i8mm", "bf16", "sve", "sve2")


def cpu_features(cpuinfo: str = "/proc/cpuinfo") -> list[str]:
    """The SPEED_FEATURES this CPU has, from the first ``flags``/``Features`` line of /proc/cpuinfo."""
    try:
        with open(cpuinfo) as f:
            for line in f:
                if line.startswith(("flags", "Features")):
                    present = set(line.split(":", 1)[1].split())
                    return [name for name in SPEED_FEATURES if name in present]
    except OSError:
        pass
    return []


def physical_cores(cpuinfo: str = "/proc/cpuinfo") -> int | None:
    """Distinct (physical id, core id) pairs among the CPUs this process may use; None where unknown."""
    try:
        allowed = os.sched_getaffinity(0)
        cores, processor, package = set(), None, "0"
        with open(cpuinfo) as f:
            for line in f:
                key, _, value = (part.strip() for part in line.partition(":"))
                if key == "processor":
                    processor = int(value)
                elif key == "physical id":
                    package = value
                elif key == "core id" and processor in allowed:
                    cores.add((package, value))
        return len(cores) or None
    except (OSError, ValueError, AttributeError):
        return None
