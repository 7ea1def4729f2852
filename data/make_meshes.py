"""Write the project's small test meshes to data/meshes/ (and the default scene's to diffphong/data/) as OBJ files.

Run as `python data/make_meshes.py`. Every mesh is built with `trimesh.creation`, turned so that its
axis is +y, and written with outward counter-clockwise faces; the script refuses to write a mesh
whose winding is inconsistent or whose signed volume is not positive.
"""

import pathlib

import numpy as np
import trimesh

OUT = pathlib.Path(__file__).resolve().parent / "meshes"
# The bundled default scene's mesh and the README's cylinder ship inside the package, beside default.toml.
PACKAGE_DATA = pathlib.Path(__file__).resolve().parents[1] / "diffphong" / "data"
PACKAGED = ("sphere", "cylinder")

# trimesh builds solids of revolution around +z; a -90 degree turn about x takes +z to +y.
Z_TO_Y = trimesh.transformations.rotation_matrix(-np.pi / 2, [1.0, 0.0, 0.0])


def sphere() -> trimesh.Trimesh:
    return trimesh.creation.icosphere(subdivisions=3, radius=1.0)


def cylinder() -> trimesh.Trimesh:
    tm = trimesh.creation.cylinder(radius=0.5, height=1.5, sections=32)
    tm.apply_transform(Z_TO_Y)
    return tm


def cone() -> trimesh.Trimesh:
    tm = trimesh.creation.cone(radius=0.6, height=1.2, sections=32)
    # The base sits at z = 0; centre the bounding box on the origin before turning.
    tm.apply_translation([0.0, 0.0, -0.6])
    tm.apply_transform(Z_TO_Y)
    return tm


def torus() -> trimesh.Trimesh:
    tm = trimesh.creation.torus(major_radius=0.7, minor_radius=0.3)
    tm.apply_transform(Z_TO_Y)
    return tm


MESHES = {"sphere": sphere, "cylinder": cylinder, "cone": cone, "torus": torus}


def main() -> None:
    OUT.mkdir(parents=True, exist_ok=True)
    for name, make in MESHES.items():
        tm = make()
        if not (tm.is_winding_consistent and tm.volume > 0):
            raise RuntimeError(f"{name}: faces are not consistently wound outwards")
        text = trimesh.exchange.obj.export_obj(tm, include_normals=False, digits=12)
        for folder in (OUT, PACKAGE_DATA) if name in PACKAGED else (OUT,):
            path = folder / f"{name}.obj"
            path.write_text(text)
            print(f"{path}: {len(tm.vertices)} vertices, {len(tm.faces)} faces, volume {tm.volume:.4f}")


if __name__ == "__main__":
    main()
