"""URDF robots through MuJoCo's own URDF compiler.

MuJoCo compiles URDF directly, but robot packages write mesh paths as ``package://PKG/...`` (or
relative to the URDF), keep visual meshes in formats MuJoCo cannot read (COLLADA), and some ship
a thin ``.urdf`` that is really xacro. ``urdf_spec(path)`` prepares the text and hands it to
``MjSpec.from_string``:

- xacro macros are expanded with the ``xacro`` package when the file uses them (a clear error
  when it is not installed);
- ``<visual>`` elements are dropped: only collision geometry matters for checking, and MuJoCo
  discards URDF visuals anyway (``discardvisual``);
- every collision mesh path becomes absolute: ``package://PKG/rest`` resolves against the nearest
  folder named ``PKG`` above the URDF (how packages install their share folder) or on
  ``$ROS_PACKAGE_PATH``; other paths against the URDF's folder. A mesh that is not found is a
  SceneError naming every missing file. COLLADA (``.dae``) collision meshes are converted to
  ``.obj`` with trimesh into the cache (``pathmod.cache``, keyed by the file's content);
- ``<mujoco><compiler strippath="false"/></mujoco>`` keeps those absolute paths (MuJoCo strips
  URDF mesh paths to their base name by default).

The scene's ``xml`` is the prepared URDF text: it loads on its own, from any folder.
"""

from __future__ import annotations

import hashlib
import os
import xml.etree.ElementTree as ET

import mujoco

from ..cache import cache_dir
from ..scene import SceneError

_MUJOCO_READS = (".stl", ".obj", ".msh")


def _package_root(pkg: str, urdf_dir: str) -> str | None:
    d = urdf_dir
    while True:
        if os.path.basename(d) == pkg:
            return d
        parent = os.path.dirname(d)
        if parent == d:
            break
        d = parent
    for base in filter(None, os.environ.get("ROS_PACKAGE_PATH", "").split(os.pathsep)):
        if os.path.isdir(os.path.join(base, pkg)):
            return os.path.join(base, pkg)
    return None


def _resolve(filename: str, urdf_dir: str) -> str:
    if filename.startswith("package://"):
        pkg, _, rest = filename[len("package://"):].partition("/")
        root = _package_root(pkg, urdf_dir)
        return os.path.join(root, rest) if root else filename
    if filename.startswith("file://"):
        filename = filename[len("file://"):]
    return filename if os.path.isabs(filename) else os.path.join(urdf_dir, filename)


def _as_obj(path: str) -> str:
    """A COLLADA mesh as an .obj MuJoCo can read (cached by content)."""
    try:
        import trimesh
    except ImportError:
        raise SceneError(f"collision mesh {path} is COLLADA: converting it needs trimesh and pycollada "
                         "(pip install 'pathmod[mesh]')") from None
    with open(path, "rb") as f:
        key = hashlib.sha256(f.read()).hexdigest()[:24]
    out = os.path.join(cache_dir("meshes"), f"{key}.obj")
    if not os.path.isfile(out):
        try:
            mesh = trimesh.load(path, force="mesh")
        except Exception as e:
            raise SceneError(f"cannot read collision mesh {path}: {e}") from None
        os.makedirs(os.path.dirname(out), exist_ok=True)
        tmp = f"{out}.{os.getpid()}"
        mesh.export(tmp, file_type="obj")
        os.replace(tmp, out)
    return out


def _expand_xacro(path: str) -> str:
    try:
        import xacro
    except ImportError:
        raise SceneError(f"{path} uses xacro macros: pip install xacro (or expand it with xacro first)") from None
    try:
        return xacro.process_file(path).toxml()
    except Exception as e:
        raise SceneError(f"cannot expand the xacro in {path}: {e}") from None


def prepare_urdf(path: str) -> str:
    """The URDF's text made loadable by MuJoCo from anywhere (see the module docstring)."""
    try:
        with open(path, encoding="utf-8") as f:
            text = f.read()
    except (OSError, UnicodeDecodeError) as e:
        raise SceneError(f"cannot read URDF {path}: {e}") from None
    if "xmlns:xacro" in text or "<xacro:" in text:
        text = _expand_xacro(path)
    try:
        root = ET.fromstring(text)
    except ET.ParseError as e:
        raise SceneError(f"URDF {path} is not valid XML: {e}") from None
    if root.tag != "robot":
        raise SceneError(f"{path} is not a URDF (its root element is <{root.tag}>, not <robot>)")
    base = os.path.dirname(os.path.abspath(path))
    for link in root.iter("link"):
        for visual in list(link.findall("visual")):
            link.remove(visual)
    missing = []
    for mesh in root.iter("mesh"):
        name = mesh.get("filename", "")
        f = _resolve(name, base)
        if not os.path.isfile(f):
            missing.append(name if f == name else f"{name} ({f})")
            continue
        if f.lower().endswith(".dae"):
            f = _as_obj(f)
        elif not f.lower().endswith(_MUJOCO_READS):
            raise SceneError(f"URDF {path}: MuJoCo cannot read collision mesh {name} (stl, obj or msh)")
        mesh.set("filename", f)
    if missing:
        raise SceneError(f"URDF {path}: collision mesh file(s) not found: {', '.join(missing)}")
    ext = root.find("mujoco")
    if ext is None:
        ext = ET.SubElement(root, "mujoco")
    comp = ext.find("compiler")
    if comp is None:
        comp = ET.SubElement(ext, "compiler")
    comp.set("strippath", "false")
    comp.attrib.pop("meshdir", None)
    return ET.tostring(root, encoding="unicode")


def urdf_spec(path: str) -> tuple[str, mujoco.MjSpec]:
    """(prepared URDF text, its MjSpec) for ``Scene.from_xml``."""
    text = prepare_urdf(path)
    try:
        return text, mujoco.MjSpec.from_string(text)
    except Exception as e:
        raise SceneError(f"MuJoCo cannot compile URDF {path}: {e}") from None
