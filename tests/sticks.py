"""Stick-figure skeletons with known correspondence, for matching and joint tests."""
import numpy as np

# A stick humanoid, mm: name -> (position, parent). Left is +x.
HUMANOID = {
    "pelvis": ((0, 0, 150), None), "chest": ((0, 0, 215), "pelvis"),
    "head": ((0, 0, 290), "chest"),
    "l_elbow": ((55, 0, 200), "chest"), "l_hand": ((100, 0, 175), "l_elbow"),
    "r_elbow": ((-55, 0, 200), "chest"), "r_hand": ((-100, 0, 175), "r_elbow"),
    "l_knee": ((20, 0, 80), "pelvis"), "l_foot": ((22, 0, 5), "l_knee"),
    "r_knee": ((-20, 0, 80), "pelvis"), "r_foot": ((-22, 0, 5), "r_knee"),
}


def stick(joints=HUMANOID, step=None, rng=None, noise=0.0, extra=()):
    """Nodes and edges of a stick figure; `step` (mm) resamples every bone like an extracted
    skeleton; returns (nodes, edges, name -> node id)."""
    names = list(joints)
    nodes, edges, ids = [], [], {}
    for n in names:
        ids[n] = len(nodes)
        nodes.append(np.array(joints[n][0], float))
    for n in names:
        parent = joints[n][1]
        if parent is None:
            continue
        a, b = ids[parent], ids[n]
        if step:
            k = max(int(np.linalg.norm(nodes[b] - nodes[a]) // step), 1)
            prev = a
            for t in np.linspace(0, 1, k + 1)[1:-1]:
                nodes.append(nodes[a] * (1 - t) + nodes[b] * t)
                edges.append((prev, len(nodes) - 1))
                prev = len(nodes) - 1
            edges.append((prev, b))
        else:
            edges.append((a, b))
    for a, b in extra:
        edges.append((ids[a], ids[b]))
    nodes = np.array(nodes)
    if noise:
        nodes = nodes + rng.normal(0, noise, nodes.shape)
    return nodes, np.array(edges), ids


def posed(joints, name, angle, axis=(0, 1, 0)):
    """Rotate the subtree below `name` about its parent joint."""
    from scipy.spatial.transform import Rotation
    pivot = np.array(joints[joints[name][1]][0], float)
    R = Rotation.from_rotvec(np.asarray(axis, float) * angle).as_matrix()
    out = dict(joints)
    below = {name}
    changed = True
    while changed:
        changed = False
        for n, (_, p) in joints.items():
            if p in below and n not in below:
                below.add(n)
                changed = True
    for n in below:
        out[n] = (tuple(R @ (np.array(joints[n][0], float) - pivot) + pivot), joints[n][1])
    return out


# A humanoid whose shoulders and hips sit off the skeleton's junctions, as on a real figure:
# the curve skeleton branches at the chest and pelvis, the joints are further out.
JOINTED = {
    "pelvis": ((0, 0, 150), None), "chest": ((0, 0, 215), "pelvis"),
    "neck": ((0, 0, 240), "chest"), "head": ((0, 0, 295), "neck"),
    "l_shoulder": ((30, 0, 215), "chest"), "l_elbow": ((80, 0, 215), "l_shoulder"),
    "l_hand": ((130, 0, 215), "l_elbow"),
    "r_shoulder": ((-30, 0, 215), "chest"), "r_elbow": ((-80, 0, 215), "r_shoulder"),
    "r_hand": ((-130, 0, 215), "r_elbow"),
    "l_hip": ((18, 0, 135), "pelvis"), "l_knee": ((18, 0, 75), "l_hip"),
    "l_foot": ((18, 0, 5), "l_knee"),
    "r_hip": ((-18, 0, 135), "pelvis"), "r_knee": ((-18, 0, 75), "r_hip"),
    "r_foot": ((-18, 0, 5), "r_knee"),
}


# JOINTED with the left hand resting on the left hip (the simulator's hand_on_hip): the upper
# arm hangs down and out, the forearm runs in to the hip, and the skeleton closes a loop
# through the hand (`HAND_ON_HIP_EDGE`).
HAND_ON_HIP = dict(JOINTED, l_elbow=((60, 0, 175), "l_shoulder"), l_hand=((24.6, 0, 139.6), "l_elbow"))
HAND_ON_HIP_EDGE = [("l_hand", "l_hip")]
