"""The robot of the benchmark's scenes: ManiSkill's Panda, drawn with lighter visual meshes.

On a CPU (Mesa lavapipe) a picture of the 128 x 128 camera costs what its vertices cost, and
ManiSkill's Panda draws 136k triangles (most of a scene's), so rendering took four fifths of the
data set's conversion. :func:`decimated_urdf` makes, once, a copy of its URDF whose visual
meshes are decimated to a tenth (14k triangles) by quadric edge collapse
(``fast-simplification``, the decimator PyVista and trimesh use), each part keeping its
material; the collision meshes, the kinematics and the SRDF are the installed files, so the
physics, the motion planner and every recorded state are unchanged. Only what a camera sees of
the arm changes: its outline, by a pixel here and there (``tests/sim/test_robot.py`` restores
a real demonstration in both and compares the focused objects).

:class:`FocusPanda` is that Panda, what :class:`~cbfocus.sim.tasks.base.FocusTableEnv` loads
for ``robot_uids="panda"`` unless ``robot_visuals="original"``. The copy lives in
``$CBF_CACHE/panda-decimated-<key>/`` (``key``: the hash of the source URDF, SRDF and meshes,
the ratio, this module's decimation version and the two libraries' versions), written to a
temporary folder and renamed, so processes making it at once do not collide. Making it takes
about a second; it is done when the first env of a process is built, never on import.
"""

from __future__ import annotations

import functools
import hashlib
import os
import shutil
import tempfile
from pathlib import Path
from xml.etree import ElementTree

from mani_skill.agents.robots.panda.panda import Panda

KEEP = 0.1            # the fraction of each visual part's triangles kept
MIN_FACES = 500       # parts with fewer triangles are copied as they are
VERSION = 1           # of decimate_glb: a change to it makes a new copy


def source_urdf() -> Path:
    return Path(Panda.urdf_path)


def _key(files: list[Path], keep: float) -> str:
    from importlib.metadata import version

    libs = ":".join(version(d) for d in ("trimesh", "fast-simplification"))
    h = hashlib.sha256(f"{keep}:{MIN_FACES}:{VERSION}:{libs}".encode())
    for p in files:
        h.update(p.name.encode())
        h.update(p.read_bytes())
    return h.hexdigest()[:12]


def decimate_glb(src: Path, dst: Path, keep: float = KEEP) -> tuple[int, int]:
    """One visual mesh file (glTF binary) with every part of ``MIN_FACES`` triangles or more
    decimated to ``keep`` of them; returns the triangle counts before and after. The parts'
    vertices are welded first (the files store every triangle's corners apart, which a
    decimator would take for separate pieces)."""
    import fast_simplification
    import trimesh

    scene = trimesh.load(src, force="scene")
    before = after = 0
    for name, part in list(scene.geometry.items()):
        before += len(part.faces)
        if len(part.faces) < MIN_FACES:
            after += len(part.faces)
            continue
        welded = trimesh.Trimesh(part.vertices, part.faces, process=True)
        v, f = fast_simplification.simplify(welded.vertices, welded.faces, target_reduction=1.0 - keep)
        material = getattr(part.visual, "material", None)
        visual = trimesh.visual.TextureVisuals(material=material) if material is not None else None
        scene.geometry[name] = trimesh.Trimesh(v, f, visual=visual, process=False)
        after += len(f)
    scene.export(dst)
    return before, after


def decimated_urdf(cache: Path | None = None, keep: float = KEEP) -> Path:
    """The URDF of ManiSkill's Panda with decimated visual meshes (made once into ``cache``,
    default ``$CBF_CACHE``); its SRDF lies beside it, as ManiSkill's motion planner expects.
    Known once per process (scenes with variation rebuild the robot at every reset)."""
    from cbfocus.sim.setup import cache_dir

    return _decimated_urdf((cache or cache_dir()).absolute(), keep)


@functools.lru_cache(maxsize=8)
def _decimated_urdf(cache: Path, keep: float) -> Path:
    urdf = source_urdf()
    root = ElementTree.fromstring(urdf.read_text())
    visual = sorted({m.get("filename") for m in root.iterfind(".//visual/geometry/mesh")})
    meshes = [urdf.parent / v for v in visual]
    collision = sorted({str(Path(m.get("filename")).parent) for m in root.iterfind(".//collision/geometry/mesh")})
    sources = [urdf, urdf.with_suffix(".srdf"), *meshes, *(f for c in collision for f in sorted((urdf.parent / c).iterdir()))]
    out = cache / f"panda-decimated-{_key(sources, keep)}"
    made = out / urdf.name
    if made.exists():
        return made
    out.parent.mkdir(parents=True, exist_ok=True)
    tmp = Path(tempfile.mkdtemp(prefix=out.name + ".", dir=out.parent))
    try:
        for rel, src in zip(visual, meshes):
            dst = tmp / rel
            dst.parent.mkdir(parents=True, exist_ok=True)
            if src.suffix == ".glb":
                decimate_glb(src, dst, keep)
            else:
                shutil.copy(src, dst)
        # the same relative paths as the original (mplib resolves them against the URDF's folder and
        # reads the convex parts beside each collision mesh): the collision folders are copied whole
        for rel in collision:
            shutil.copytree(urdf.parent / rel, tmp / rel, dirs_exist_ok=True)
        shutil.copy(urdf, tmp / urdf.name)
        shutil.copy(urdf.with_suffix(".srdf"), tmp / urdf.with_suffix(".srdf").name)
        tmp.chmod(0o755)   # mkdtemp's folder is the user's alone; the cache may be shared
        try:
            os.rename(tmp, out)
        except OSError:   # another process made it first
            if not made.exists():
                raise
    finally:
        shutil.rmtree(tmp, ignore_errors=True)
    return made


class FocusPanda(Panda):
    """ManiSkill's Panda (same uid, controllers, collision meshes and SRDF) drawn with the
    decimated visual meshes of :func:`decimated_urdf`."""

    def __init__(self, *args, **kwargs):
        self.urdf_path = str(decimated_urdf())
        super().__init__(*args, **kwargs)
