"""Where the Unitree G1 model comes from: the ``example-robot-data`` package's ``g1_description``.

Nothing is downloaded at run time; the URDF and its meshes are files of an installed PyPI package.
"""

from __future__ import annotations

import hashlib
import site
import sys
import sysconfig
from dataclasses import dataclass
from functools import cache
from pathlib import Path

from .exceptions import ModelNotFoundError

G1_URDF_NAME = "g1_29dof_with_hand_rev_1_0.urdf"
_RELATIVE = Path("cmeel.prefix/share/example-robot-data/robots/g1_description")


@dataclass(frozen=True)
class G1Files:
    """The URDF of the G1 with hands and the folder of its STL meshes."""

    urdf: Path
    mesh_dir: Path

    def hashes(self) -> dict[str, str]:
        """SHA-256 of the URDF and of every mesh, keyed by file name, for the session log."""
        return _hashes(self.urdf, self.mesh_dir)


def _candidate_roots() -> list[Path]:
    roots = [Path(p) for p in sysconfig.get_paths().values()]
    roots += [Path(p) for p in site.getsitepackages()] + [Path(site.getusersitepackages())]
    roots += [Path(p) for p in sys.path if p]
    return roots


@cache
def find_g1_files() -> G1Files:
    """Locate the G1 description inside the installed ``example-robot-data`` package."""
    for root in _candidate_roots():
        base = root / _RELATIVE
        urdf = base / "urdf" / G1_URDF_NAME
        if urdf.is_file() and (base / "meshes").is_dir():
            return G1Files(urdf=urdf, mesh_dir=base / "meshes")
    raise ModelNotFoundError(
        f"the Unitree G1 model ({G1_URDF_NAME}) was not found in site-packages; "
        "install it with `pip install example-robot-data`"
    )


@cache
def _hashes(urdf: Path, mesh_dir: Path) -> dict[str, str]:
    files = [urdf, *sorted(mesh_dir.glob("*.STL"))]
    return {f.name: hashlib.sha256(f.read_bytes()).hexdigest() for f in files}
