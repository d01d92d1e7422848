"""glTF 2.0: skin animations read from the Khronos Fox, skinned animated binaries written and
checked by the Khronos glTF validator (installed from the npm registry on first use)."""
import json
import shutil
import subprocess
from pathlib import Path

import numpy as np
import pygltflib
import pytest

from sim.figures import make_figure
from skeleton.animation import Animation
from skeleton.bvh import read_bvh
from skeleton.gltf import GltfError, read_gltf_animation, write_glb
from skeleton.skinning import bone_weights
from skeleton.transfer import transfer_animation

ROOT = Path(__file__).resolve().parents[1]
DATA = ROOT.parent / "shared" / "data"
VALIDATOR_VERSION = "2.0.0-dev.3.10"


@pytest.fixture(scope="session")
def validator() -> Path:
    """The Khronos validator package, installed once into .venv/node."""
    prefix = ROOT / ".venv" / "node"
    pkg = prefix / "node_modules" / "gltf-validator"
    if not (pkg / "package.json").exists():
        npm = shutil.which("npm")
        assert npm, "npm is needed to install the Khronos glTF validator"
        subprocess.run([npm, "install", "--silent", "--no-audit", "--no-fund", "--prefix",
                        str(prefix), f"gltf-validator@{VALIDATOR_VERSION}"], check=True, timeout=300)
    return pkg


def validate(validator: Path, path: Path) -> dict:
    out = subprocess.run(["node", str(ROOT / "tests" / "gltf_validate.cjs"), str(path)],
                         env={"GLTF_VALIDATOR": str(validator), "PATH": "/usr/bin:/bin:/usr/local/bin"},
                         capture_output=True, text=True, timeout=120)
    assert out.returncode == 0, out.stderr
    return json.loads(out.stdout)


@pytest.fixture(scope="module")
def transferred(tmp_path_factory):
    fig = make_figure("humanoid", "rest", resolution_mm=4)
    anim = Animation.from_bvh(read_bvh(DATA / "bvh" / "131_03.bvh")).resample(np.arange(0, 1.0, 1 / 30))
    res = transfer_animation(anim, fig.rest_joints, np.array(fig.bones))
    rig, carrier = res.joint_rig()
    bones = np.flatnonzero(res.parents >= 0)
    idx, w = bone_weights(fig.vertices, res.rest[res.parents[bones]], res.rest[bones])
    path = tmp_path_factory.mktemp("glb") / "out.glb"
    write_glb(path, rig, fig.vertices, fig.faces, carrier[bones][idx], w)
    return path, fig, rig


def test_written_glb_passes_the_khronos_validator(validator, transferred):
    path, _, _ = transferred
    report = validate(validator, path)
    assert report["errors"] == 0, report["messages"]
    assert report["warnings"] == 0, report["messages"]


def test_a_joint_named_twice_for_a_vertex_is_written_once_with_the_summed_weight(validator, transferred, tmp_path):
    """Two source bones carried onto one target bone name the same joint twice: glTF allows
    one non-zero weight per joint and vertex (the validator's ACCESSOR_JOINTS_INDEX_DUPLICATE)."""
    _, fig, rig = transferred
    V = len(fig.vertices)
    joints4 = np.tile([3, 5, 3, 7], (V, 1))
    weights4 = np.tile([0.4, 0.3, 0.2, 0.1], (V, 1))
    path = tmp_path / "dup.glb"
    write_glb(path, rig, fig.vertices, fig.faces, joints4, weights4)
    assert validate(validator, path)["errors"] == 0
    g = pygltflib.GLTF2().load(str(path))
    attr = g.meshes[0].primitives[0].attributes
    blob = g.binary_blob()

    def read(acc_id, dtype):
        acc = g.accessors[acc_id]
        view = g.bufferViews[acc.bufferView]
        at = (view.byteOffset or 0) + (acc.byteOffset or 0)
        return np.frombuffer(blob, dtype, acc.count * 4, at).reshape(-1, 4)
    w = read(attr.WEIGHTS_0, np.float32)
    j = read(attr.JOINTS_0, np.uint16 if g.accessors[attr.JOINTS_0].componentType == 5123 else np.uint8)
    assert np.allclose(w[0], [0.6, 0.3, 0.0, 0.1]) and j[0].tolist() == [3, 5, 0, 7]


def test_written_glb_holds_mesh_skin_and_animation(transferred):
    path, fig, rig = transferred
    g = pygltflib.GLTF2().load(str(path))
    assert len(g.skins[0].joints) == len(rig.names)
    prim = g.meshes[0].primitives[0]
    assert prim.attributes.JOINTS_0 is not None and prim.attributes.WEIGHTS_0 is not None
    assert g.accessors[prim.attributes.POSITION].count == len(fig.vertices)
    assert len(g.animations[0].channels) == len(rig.names) + 1
    # Round trip: the animation read back equals what was written.
    back = read_gltf_animation(path, 0)
    P_back = back.positions()
    name_to_back = {n: i for i, n in enumerate(back.names)}
    order = [name_to_back[n] for n in rig.names]
    assert np.allclose(back.rest[order], rig.rest, atol=1e-2)
    # Joint paths after forward kinematics match the rig's own, frame by frame (mm).
    R = rig.rotations
    P = np.empty((len(rig.times),) + rig.rest.shape)
    for j, p in enumerate(rig.parents):
        P[:, j] = rig.root_positions if p < 0 else P[:, p] + np.einsum("fij,j->fi", R[:, p], rig.rest[j] - rig.rest[p])
    assert np.abs(P_back[:, order] - P).max() < 0.05


def test_the_khronos_fox_walk_is_read_as_an_animation():
    anim = read_gltf_animation(DATA / "gltf" / "Fox" / "glTF-Binary" / "Fox.glb", "Walk", scale=10.0)
    assert len(anim.names) == 24 and anim.names[0] == "_rootJoint"
    assert anim.times[-1] == pytest.approx(0.708, abs=0.01)
    P = anim.positions()
    # The fox stands about 0.6–0.8 m tall (z up) and walks: its legs move.
    assert 500 < anim.rest[:, 2].max() < 900
    assert np.ptp(P[:, :, 2], axis=0).max() > 20
    with pytest.raises(GltfError, match="no animation 'Dance'"):
        read_gltf_animation(DATA / "gltf" / "Fox" / "glTF-Binary" / "Fox.glb", "Dance")


def test_transfer_command_with_weights_from_a_skinned_gltf(validator, tmp_path, capsys):
    """The Fox's walk and its skin weights onto a humanoid's skeleton and mesh: a valid .glb."""
    from api.cli import main
    fig = make_figure("humanoid", "rest", resolution_mm=5)
    fig.save(tmp_path / "fig")
    fox = DATA / "gltf" / "Fox" / "glTF-Binary" / "Fox.glb"
    with pytest.raises(SystemExit) as e:
        main(["transfer", "--animation", str(fox), "--clip", "Walk", "--unit-mm", "10",
              "--target", str(tmp_path / "fig" / "skeleton.json"), "--mesh", str(tmp_path / "fig" / "mesh.ply"),
              "--weights", str(fox), "--out", str(tmp_path / "fox_walk.glb")])
    assert e.value.code == 0
    out = json.loads(capsys.readouterr().out.strip().splitlines()[-1])
    assert out["weights"]["method"] == "skeleton texture mapping" and out["frames"] > 10
    report = validate(validator, tmp_path / "fox_walk.glb")
    assert report["errors"] == 0, report["messages"]
