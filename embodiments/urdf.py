"""URDF sources: `package://` resolution, the local URDF path and the mesh directory.

`example-robot-data` (6.x) ships data only: `import example_robot_data` fails, and the robots lie
under `<purelib>/cmeel.prefix/share/example-robot-data/robots/`, with URDFs that reference meshes as
`package://example-robot-data/robots/...`. We find that directory ourselves and resolve `package://`
URIs against it (plus any `RobotSpec.package_dirs`). Nothing here downloads.

`PI05_ROBOT_DATA=/dir` overrides the lookup: `/dir` takes the place of `.../share/example-robot-data`
(it must hold `robots/`). A machine without the package uses this with a folder packed by
`scripts/pack_sim_assets.py` (the URDFs the simulator needs).
"""

from __future__ import annotations

import contextlib
import functools
import os
import re
import site
import sys
import sysconfig
from dataclasses import dataclass
from pathlib import Path

from embodiments.spec import RobotSpec

_ERD = "example-robot-data"
ENV_OVERRIDE = "PI05_ROBOT_DATA"
_PACKAGE_RE = re.compile(r"package://([^/\s\"']+)/")


@functools.cache
def example_robot_data_dir() -> Path:
    """`.../cmeel.prefix/share/example-robot-data` of the installed example-robot-data package, or
    `$PI05_ROBOT_DATA` where that is set."""
    override = os.environ.get(ENV_OVERRIDE)
    if override:
        cand = Path(override).expanduser().resolve()
        if not (cand / "robots").is_dir():
            raise FileNotFoundError(
                f"{ENV_OVERRIDE}={override!r}: expected a directory holding robots/, got {cand}"
            )
        return cand
    roots = [sysconfig.get_path("purelib"), sysconfig.get_path("platlib"), *site.getsitepackages(), *sys.path]
    for root in roots:
        cand = Path(root) / "cmeel.prefix" / "share" / _ERD
        if (cand / "robots").is_dir():
            return cand
    raise FileNotFoundError(
        f"example-robot-data not found: looked for cmeel.prefix/share/{_ERD}/robots under {roots[:4]} ...; "
        "install it with `pip install example-robot-data`"
    )


def package_dirs(spec: RobotSpec) -> dict[str, Path]:
    """Package name → directory for `package://` URIs (built-in example-robot-data + the spec's)."""
    out: dict[str, Path] = {}
    with contextlib.suppress(FileNotFoundError):  # a spec with its own package_dirs still works
        out[_ERD] = example_robot_data_dir()
    for name, d in spec.package_dirs:
        out[name] = Path(d).expanduser().resolve()
    return out


def resolve_uri(uri: str, packages: dict[str, Path]) -> Path:
    """A `package://PKG/rest` URI or a plain path → a local path (not checked for existence)."""
    if uri.startswith("file://"):
        return Path(uri[len("file://") :])
    if not uri.startswith("package://"):
        return Path(uri).expanduser()
    pkg, _, rest = uri[len("package://") :].partition("/")
    if pkg not in packages:
        raise ValueError(
            f"URI {uri!r}: unknown package {pkg!r}; known packages: {sorted(packages)} "
            "(add it with RobotSpec.package_dirs=(('PKG', '/path'),))"
        )
    return packages[pkg] / rest


@dataclass(frozen=True, kw_only=True)
class UrdfFiles:
    """Where a robot's files lie on this machine.

    Attributes:
        urdf_path: the URDF file (as shipped: it may still contain `package://` mesh URIs).
        mesh_dir: the directory holding the robot's meshes.
        package_dirs: package → directory, for resolving the URDF's `package://` mesh URIs.
    """

    urdf_path: Path
    mesh_dir: Path
    package_dirs: dict[str, Path]

    def local_urdf_text(self) -> str:
        """The URDF text with every `package://PKG/` URI replaced by an absolute local path
        (what MuJoCo's URDF compiler and other tools without ROS package lookup need)."""
        text = self.urdf_path.read_text()

        def sub(m: re.Match[str]) -> str:
            pkg = m.group(1)
            if pkg not in self.package_dirs:
                raise ValueError(f"{self.urdf_path}: mesh URI uses unknown package {pkg!r}")
            return str(self.package_dirs[pkg]) + "/"

        return _PACKAGE_RE.sub(sub, text)


def resolve_urdf(spec: RobotSpec) -> UrdfFiles:
    """The resolved local URDF path and mesh directory of a robot (raises if the URDF is missing)."""
    packages = package_dirs(spec)
    path = resolve_uri(spec.urdf, packages).resolve()
    if not path.is_file():
        raise FileNotFoundError(
            f"robot {spec.name!r}: URDF {spec.urdf!r} resolves to {path}, which does not exist"
        )
    if spec.mesh_dir is not None:
        mesh_dir = resolve_uri(spec.mesh_dir, packages).resolve()
    else:
        # example-robot-data layout: <robot>_description/{urdf,robots}/X.urdf beside .../meshes.
        cands = [path.parent.parent / "meshes", path.parent / "meshes"]
        mesh_dir = next((c for c in cands if c.is_dir()), path.parent)
    return UrdfFiles(urdf_path=path, mesh_dir=mesh_dir, package_dirs=packages)
