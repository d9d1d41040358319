"""A small synthetic SMPL-X model file with the official npz key layout (the real files are
licence-gated and never on this machine): a torus with random shape/pose blend shapes."""
import numpy as np

PARENTS = [-1, 0, 0, 0, 1, 2, 3, 4, 5, 6, 7, 8, 9, 9, 9, 12, 13, 14, 16, 17, 18, 19, 15, 15, 15,
           20, 25, 26, 20, 28, 29, 20, 31, 32, 20, 34, 35, 20, 37, 38,
           21, 40, 41, 21, 43, 44, 21, 46, 47, 21, 49, 50, 21, 52, 53]


def torus(rings: int, segments: int):
    u, v = np.meshgrid(np.linspace(0, 2 * np.pi, rings, endpoint=False),
                       np.linspace(0, 2 * np.pi, segments, endpoint=False), indexing="ij")
    vertices = np.stack([(0.5 + 0.2 * np.cos(v)) * np.cos(u), 0.2 * np.sin(v), (0.5 + 0.2 * np.cos(v)) * np.sin(u)], -1)
    i, j = np.meshgrid(np.arange(rings), np.arange(segments), indexing="ij")
    a, b = i * segments + j, ((i + 1) % rings) * segments + j
    c, d = ((i + 1) % rings) * segments + (j + 1) % segments, i * segments + (j + 1) % segments
    faces = np.concatenate([np.stack([a, c, b], -1).reshape(-1, 3), np.stack([a, d, c], -1).reshape(-1, 3)])  # outward
    return vertices.reshape(-1, 3), faces


def write_synthetic_smplx(path, rings: int = 12, segments: int = 30, seed: int = 0, components: int = 400):
    rng = np.random.default_rng(seed)
    vertices, faces = torus(rings, segments)
    count, joints = len(vertices), len(PARENTS)
    regressor = np.zeros((joints, count))
    for j in range(joints):
        regressor[j, rng.choice(count, 3, replace=False)] = 1 / 3
    weights = np.zeros((count, joints))
    for v in range(count):
        weights[v, rng.choice(joints, 3, replace=False)] = rng.dirichlet(np.ones(3))
    kintree = np.stack([np.array(PARENTS, dtype=np.int64) % 2**32, np.arange(joints)]).astype(np.uint32)
    np.savez(
        path,
        v_template=vertices.astype(np.float32),
        f=faces.astype(np.uint32),
        shapedirs=(0.01 * rng.normal(size=(count, 3, components))).astype(np.float32),
        posedirs=(0.002 * rng.normal(size=(count, 3, 9 * (joints - 1)))).astype(np.float32),
        J_regressor=regressor.astype(np.float32),
        kintree_table=kintree,
        weights=weights.astype(np.float32),
        hands_componentsl=np.zeros((45, 45), np.float32),  # present in real files, unused here
    )
    return path
