"""What a measurement ran on: Python, CPU model and count, platform, torch (every record keeps it)."""

from __future__ import annotations

import os
import platform


def machine_info() -> dict:
    """What the figures were measured on."""
    info = {"python": platform.python_version(), "cpu_count": os.cpu_count(), "platform": platform.platform()}
    try:
        with open("/proc/cpuinfo") as f:
            for line in f:
                if line.startswith("model name"):
                    info["cpu"] = line.split(":", 1)[1].strip()
                    break
    except OSError:
        pass
    try:
        import torch

        info["torch"] = torch.__version__
    except ImportError:
        pass
    return info
