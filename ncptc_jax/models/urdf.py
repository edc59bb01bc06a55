"""URDF robot descriptions as a first-class input, through MuJoCo's own URDF compiler.

`prepare(text, base_dir)` parses the URDF with `xml.etree` first, refuses what is out of
scope with a `ModelError` that names the element, rewrites what MuJoCo would stop on, and
returns URDF text that `mujoco.MjModel.from_xml_string` compiles from any working
directory (the text `MJCFArm.xml` keeps, so the MJX plant loads the same model):

* **Fixed base.** MuJoCo welds a URDF's root link to the world (a URDF cannot say that its
  root floats; MuJoCo adds no free joint), and with `fusestatic` the root link is merged
  into the world body. So the base is fixed by construction; a `floating` joint (MuJoCo
  would make it a free joint, i.e. a floating base) or a `planar` one is refused, naming
  the joint. Several root links (a forest) and links without a parent chain are refused.
* **Joints.** `revolute` (hinge, with its `<limit lower upper>` as the joint range),
  `continuous` (hinge, unlimited), `prismatic` (slide) and `fixed`. Fixed joints are merged
  into their parent body (MuJoCo's `fusestatic`, set on explicitly in a `<mujoco><compiler>`
  element). A `<mimic>` joint (coupled through an equality constraint, which the plants run
  without) is refused.
* **Closed chains.** A link that is the child of two joints is refused, naming the link.
* **Geometry.** `<visual>` elements are removed (MuJoCo discards them by default too:
  `discardvisual`), so their meshes are never opened. A `<collision>` mesh whose file is
  absent (`package://...`: no ROS package path here; a relative path that does not exist
  beside the URDF) is removed with a `ModelWarning` naming the link, instead of stopping
  the load; the link's `<inertial>` is kept. A mesh that exists is given by its absolute
  path (`strippath` off), so the text compiles from anywhere. Contacts are off in every
  plant of this library, so collision geometry never enters the dynamics.

`limits(text)` reads each movable joint's `<limit effort velocity lower upper>` (MuJoCo
keeps the range and turns effort into `actuatorfrcrange`, but drops the velocity limit).

The dynamics are MuJoCo's compile of the URDF: joint `<dynamics damping>` becomes the
viscous damping the library models; `<dynamics friction>` becomes `frictionloss`, a
constraint the plants run without (a `ModelWarning` says so). URDF has no rotor armature
(MuJoCo's is 0).
"""
from __future__ import annotations

import re
import warnings
import xml.etree.ElementTree as ET
from pathlib import Path

from ncptc_jax.models.numbers import finite_or_none


class ModelError(ValueError):
    """A model (MJCF or URDF) the library cannot use: `element` names it ("joint 'elbow'",
    "link 'base'"), the message says why and what is supported. The app layer turns it into
    a ConfigError (`arm.model: joint 'elbow': ...`, `init: joint 'elbow': ...`)."""

    def __init__(self, element: str, message: str):
        super().__init__(f"{element}: {message}")
        self.element = element
        self.message = message


class ModelWarning(UserWarning):
    """Something in a model the library changes or ignores (a collision mesh that is not
    there, joint friction the plants leave out); the message names the element."""


SUPPORTED_JOINTS = ("revolute", "continuous", "prismatic", "fixed")
COMPILER = {"fusestatic": "true", "discardvisual": "true", "strippath": "false"}


_COMMENT = re.compile(r"<!--.*?-->", re.DOTALL)
_FIRST_TAG = re.compile(r"<\s*([A-Za-z_][\w.:-]*)")


def _strip(text: str) -> str:
    """The text without XML comments and declarations (MuJoCo's parser takes '--' inside a
    comment, which strict XML parsers refuse)."""
    return re.sub(r"<\?.*?\?>", "", _COMMENT.sub("", text), flags=re.DOTALL)


def is_urdf_text(text: str) -> bool:
    """True if the XML text's root element is <robot> (URDF), False for <mujoco> or anything else."""
    m = _FIRST_TAG.search(_strip(text))
    return bool(m) and m.group(1).rsplit(":", 1)[-1] == "robot"


def _local(tag):
    return tag.rsplit("}", 1)[-1] if isinstance(tag, str) else ""


def _parse(text):
    try:
        root = ET.fromstring(_strip(text))
    except ET.ParseError as exc:
        raise ModelError("<urdf>", f"not well-formed XML ({exc})") from None
    if _local(root.tag) != "robot":
        raise ModelError("<urdf>", f"the root element is <{_local(root.tag)}>, not <robot>")
    return root


def _mesh_file(filename: str, base_dir: Path, meshdir: str | None):
    """The absolute path of a mesh file, or None where it is not there (package:// paths
    name a ROS package that is not resolved here)."""
    f = filename.strip()
    if f.startswith("package://"):
        return None
    if f.startswith("file://"):
        f = f[len("file://"):]
    p = Path(f)
    cands = [p] if p.is_absolute() else [base_dir / p] + ([base_dir / meshdir / p] if meshdir else [])
    for c in cands:
        if c.is_file():
            return c.resolve()
    return None


def _structure(root):
    """(links, joints): link names in order; per joint (name, type, parent, child, element).
    ModelError for what is out of scope."""
    links = []
    for ln in root.findall("link"):
        name = ln.get("name")
        if not name:
            raise ModelError("link", "a <link> without a name")
        if name in links:
            raise ModelError(f"link '{name}'", "defined twice")
        links.append(name)
    if not links:
        raise ModelError("<urdf>", "no <link> elements")
    joints, parent_of = [], {}
    for jt in root.findall("joint"):
        name = jt.get("name") or "?"
        typ = jt.get("type")
        el = f"joint '{name}'"
        if typ in ("floating", "planar"):
            raise ModelError(el, f"type '{typ}': a floating (or planar) base is out of scope; the library needs a "
                             "fixed base (MuJoCo welds the root link to the world) and revolute, continuous or "
                             "prismatic joints")
        if typ not in SUPPORTED_JOINTS:
            raise ModelError(el, f"type {typ!r} is not supported; supported: revolute, continuous, prismatic "
                             "(and fixed, merged into its parent)")
        if jt.find("mimic") is not None:
            raise ModelError(el, "<mimic> couples joints through an equality constraint, which the plants run "
                             "without: coupled joints are out of scope")
        p, c = jt.find("parent"), jt.find("child")
        if p is None or c is None or not p.get("link") or not c.get("link"):
            raise ModelError(el, "needs <parent link=...> and <child link=...>")
        pl, cl = p.get("link"), c.get("link")
        for ln in (pl, cl):
            if ln not in links:
                raise ModelError(el, f"refers to link '{ln}', which is not defined")
        if cl in parent_of:
            raise ModelError(f"link '{cl}'", f"has two parents (joints '{parent_of[cl]}' and '{name}'): closed "
                             "chains are out of scope (the library takes kinematic trees)")
        parent_of[cl] = name
        joints.append((name, typ, pl, cl, jt))
    roots = [ln for ln in links if ln not in parent_of]
    if len(roots) != 1:
        what = "no root link (every link has a parent: a cycle)" if not roots else \
            f"{len(roots)} root links ({', '.join(repr(r) for r in roots)}): a URDF must be one tree"
        raise ModelError(f"link '{roots[0]}'" if roots else "<urdf>", what)
    # a cycle elsewhere leaves links that the root does not reach
    children = {}
    for name, _, pl, cl, _ in joints:
        children.setdefault(pl, []).append(cl)
    seen, stack = set(), [roots[0]]
    while stack:
        ln = stack.pop()
        if ln in seen:
            continue
        seen.add(ln)
        stack.extend(children.get(ln, []))
    lost = [ln for ln in links if ln not in seen]
    if lost:
        raise ModelError(f"link '{lost[0]}'", "is not reached from the root link (a cycle in the joints)")
    return links, joints


def prepare(text: str, base_dir) -> tuple[str, list[str]]:
    """(URDF text for MuJoCo, notes): checked (ModelError, naming the element), visual
    elements removed, absent collision meshes removed (a ModelWarning per link, also
    returned as notes), present meshes by absolute path, and a <mujoco><compiler> element
    with fusestatic, discardvisual on and strippath off."""
    base_dir = Path(base_dir)
    root = _parse(text)
    _structure(root)
    mj = root.find("mujoco")
    if mj is None:
        mj = ET.Element("mujoco")
        root.insert(0, mj)
    comp = mj.find("compiler")
    if comp is None:
        comp = ET.SubElement(mj, "compiler")
    meshdir = comp.get("meshdir")
    for k, v in COMPILER.items():
        comp.set(k, v)
    notes = []
    for ln in root.findall("link"):
        lname = ln.get("name")
        for vis in ln.findall("visual"):
            ln.remove(vis)
        for col in ln.findall("collision"):
            mesh = col.find("geometry/mesh")
            if mesh is None:
                continue
            fn = mesh.get("filename", "")
            path = _mesh_file(fn, base_dir, meshdir)
            if path is None:
                ln.remove(col)
                notes.append(f"link '{lname}': collision mesh '{fn}' not found: dropped (contacts are off in "
                             "every plant of this library; the link's inertial is kept)")
            else:
                mesh.set("filename", str(path))
    for jt in root.findall("joint"):
        dyn = jt.find("dynamics")
        fr = float(dyn.get("friction", "0") or 0) if dyn is not None else 0.0
        if fr:
            notes.append(f"joint '{jt.get('name')}': <dynamics friction={fr:g}> (Coulomb friction) is left out: "
                         "the library's model and its plants have viscous damping only")
    for msg in notes:
        warnings.warn(msg, ModelWarning, stacklevel=3)
    return ET.tostring(root, encoding="unicode"), notes


def _num(el, key):
    if el is None or el.get(key) is None:
        return None
    try:
        x = float(el.get(key))
    except ValueError:
        return None
    return finite_or_none(x)


def limits(text: str) -> dict:
    """{joint name: {"type", "lower", "upper", "effort", "velocity"}} of the movable joints
    (revolute, continuous, prismatic) as the URDF states them (None where not given;
    continuous joints have no position limits; an effort or velocity of 0 counts as not
    given, as many descriptions write 0 for "unknown")."""
    root = _parse(text)
    out = {}
    for jt in root.findall("joint"):
        typ = jt.get("type")
        if typ not in ("revolute", "continuous", "prismatic"):
            continue
        lim = jt.find("limit")
        ent = {"type": typ, "lower": None, "upper": None,
               "effort": _num(lim, "effort"), "velocity": _num(lim, "velocity")}
        if typ != "continuous":
            lo, hi = _num(lim, "lower"), _num(lim, "upper")
            if lo is not None and hi is not None and lo < hi:
                ent["lower"], ent["upper"] = lo, hi
        for k in ("effort", "velocity"):
            if ent[k] is not None and ent[k] <= 0:
                ent[k] = None
        out[jt.get("name")] = ent
    return out
