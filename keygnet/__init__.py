"""keygnet: learn better pre-defined keypoints for keypoint-voting 6DoF pose estimation."""

from __future__ import annotations

__version__ = "0.1.0"


def version_string() -> str:
    """Package version plus the git commit of the source tree when it is a checkout."""
    import subprocess
    from pathlib import Path

    root = Path(__file__).resolve().parent.parent
    try:
        out = subprocess.run(
            ["git", "-C", str(root), "describe", "--always", "--dirty"],
            capture_output=True, text=True, timeout=5, check=False,
        )
        rev = out.stdout.strip()
    except (OSError, subprocess.SubprocessError):
        rev = ""
    return f"{__version__}+{rev}" if rev else __version__
