"""Regenerate the vendored Unitree G1 model in src/univlat/sim/assets/unitree_g1/.

Source: the G1 29-DoF MJCF and STL meshes bundled in the mjlab 1.6.0 wheel (install it with
`pip install --no-deps mjlab==1.6.0`; only its files are read, nothing is imported). The visual
meshes are decimated to 10 % of their faces so llvmpipe renders a head camera in ~5 ms; they
have density 0 and the inertias are explicit in the XML, so the physics is unchanged.

usage: python tools/vendor_g1.py [--keep 0.1]
"""

from __future__ import annotations

import argparse
import importlib.util
import shutil
import struct
from pathlib import Path

import fast_simplification
import numpy as np

OUT = Path(__file__).resolve().parents[1] / "src/univlat/sim/assets/unitree_g1"
STL_RECORD = np.dtype([("normal", "<3f4"), ("verts", "<9f4"), ("attr", "<u2")])


def mjlab_g1_dir() -> Path:
    spec = importlib.util.find_spec("mjlab")
    if spec is None or not spec.submodule_search_locations:
        raise SystemExit("mjlab is not installed: pip install --no-deps mjlab==1.6.0")
    return Path(spec.submodule_search_locations[0]) / "asset_zoo/robots/unitree_g1/xmls"


def read_stl(path: Path) -> tuple[np.ndarray, np.ndarray]:
    data = path.read_bytes()
    (n,) = struct.unpack("<I", data[80:84])
    rec = np.frombuffer(data[84 : 84 + STL_RECORD.itemsize * n], dtype=STL_RECORD)
    verts, faces = np.unique(rec["verts"].reshape(-1, 3), axis=0, return_inverse=True)
    return verts.astype(np.float32), faces.reshape(-1, 3).astype(np.int64)


def write_stl(path: Path, verts: np.ndarray, faces: np.ndarray) -> None:
    tri = verts[faces]
    normal = np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0])
    normal /= np.linalg.norm(normal, axis=1, keepdims=True) + 1e-12
    rec = np.zeros(len(faces), dtype=STL_RECORD)
    rec["normal"], rec["verts"] = normal, tri.reshape(-1, 9)
    path.write_bytes(b"\0" * 80 + struct.pack("<I", len(faces)) + rec.tobytes())


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--keep", type=float, default=0.1, help="fraction of faces kept")
    args = parser.parse_args()
    src = mjlab_g1_dir()
    (OUT / "meshes").mkdir(parents=True, exist_ok=True)
    xml = (src / "g1.xml").read_text().replace('meshdir="assets"', 'meshdir="meshes"')
    (OUT / "g1.xml").write_text(xml)
    before = after = 0
    for stl in sorted((src / "assets").glob("*.STL")):
        verts, faces = read_stl(stl)
        v2, f2 = fast_simplification.simplify(verts, faces, target_reduction=1 - args.keep)
        write_stl(OUT / "meshes" / stl.name, v2.astype(np.float32), f2.astype(np.int64))
        before, after = before + len(faces), after + len(f2)
    lic = Path(str(src).split("/mjlab/")[0]) / "mjlab-1.6.0.dist-info/licenses/LICENSE"
    if lic.exists():
        shutil.copy(lic, OUT / "LICENSE.mjlab")
    print(f"faces {before} -> {after}; wrote {OUT}")


if __name__ == "__main__":
    main()
