"""Regenerate the bundled example scene ``examples/tabletop`` (made with raymvs's own generator).

    .venv/bin/python examples/make_example.py

12 views at 480x384 of a procedural table-top scene in millimetres (DTU-like camera cap), with
photo textures from the held-out split, so the shipped weights never saw it during training.
Written in the MVSNet scene layout (JPEG images, cams/, pair.txt) so it serves both
``raymvs reconstruct examples/tabletop/images out.ply`` (SfM from the images alone) and
``raymvs reconstruct --mvsnet-scene examples/tabletop out.ply`` (known cameras).
"""

from pathlib import Path

from raymvs_cli.io.scene import write_mvsnet_scene
from raymvs_cli.synthetic.generate import SynthConfig, generate_scene

SEED = 13  # chosen among a few seeds as one whose images SfM registers completely

if __name__ == "__main__":
    out = Path(__file__).resolve().parent / "tabletop"
    cfg = SynthConfig(
        views=12, width=480, height=384, layout="dtu", texture_split="test", scale_range=(1.0, 1.0)
    )
    scene = generate_scene(SEED, cfg)
    write_mvsnet_scene(out, scene.views, scene.images, scene.pairs, image_format="jpg")
    print(f"wrote {out}")
