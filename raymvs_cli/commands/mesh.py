"""``raymvs mesh CLOUD.ply MESH.ply``: a coloured triangle mesh from a fused point cloud.

Thin: read the cloud, make normals if it has none, call :func:`raymvs_cli.mvs.mesh.poisson_mesh`,
write the mesh atomically, print one summary line.
"""

from __future__ import annotations

import os
import time
from pathlib import Path

import click

from ..core.console import console
from ..core.errors import RaymvsError
from ..io.workdir import CAMERAS_COMMENT, camera_axes


def _relative_to(path: Path, folder: Path) -> str:
    """``path`` relative to ``folder`` when possible (the two can move together), else absolute."""
    try:
        return os.path.relpath(path.absolute(), folder)
    except ValueError:  # another drive (Windows)
        return str(path.absolute())


def check_mesh_output(out: Path, cloud: Path) -> None:
    """One-line errors before any work: OUT must be a writable .ply path other than CLOUD."""
    if out.suffix.lower() != ".ply":
        raise RaymvsError(f"{out}: MESH must be a .ply file")
    if out.exists() and cloud.exists() and os.path.samefile(out, cloud):
        raise RaymvsError(f"{out}: MESH is the input cloud; choose another file name")
    from ..inputs import check_writable

    check_writable(out, "mesh")


@click.command("mesh")
@click.argument("cloud", type=click.Path(path_type=Path), metavar="CLOUD.ply")
@click.argument("out", type=click.Path(path_type=Path), metavar="MESH.ply")
@click.option(
    "--depth",
    type=click.IntRange(5, 12),
    default=9,
    show_default=True,
    help="Poisson octree depth: at most 2^depth cells across the cloud. Each step up gives "
    "~4x the faces, time and memory.",
)
@click.option(
    "--trim",
    type=click.FloatRange(0.0, 1.0, max_open=True),
    default=0.05,
    show_default=True,
    help="Drop the faces touching the least supported vertices: this quantile of Poisson's "
    "vertex densities (0: keep everything; 0.1-0.2 for clouds with large holes).",
)
@click.option(
    "--cams",
    type=click.Path(exists=True, file_okay=False, path_type=Path),
    help="The cloud's cameras: MVSNet cams folder or reconstruct work folder (default: "
    "CLOUD's OUT_work/ when present). They orient the estimated normals of a cloud without "
    "normals, and the mesh names them so that `raymvs view MESH.ply` looks from the photos.",
)
def command(cloud: Path, out: Path, depth: int, trim: float, cams: Path | None) -> None:
    """Mesh the point cloud CLOUD.ply into MESH.ply (screened Poisson surface reconstruction).

    Uses the points' normals (the clouds of `raymvs reconstruct` have them) and colours: the
    mesh's vertices are coloured. Faces that few points support (--trim) and the parts outside
    the cloud's bounding box are removed. A cloud without normals gets estimated ones, turned
    towards the cameras of its work folder (--cams) or, without cameras, oriented consistently
    across the cloud and away from its centre (fine for objects; for open scenes give --cams).
    MESH.ply is a binary PLY with vertex colours and normals, written only when complete.
    """
    make_mesh(cloud, out, depth, trim, cams)


def make_mesh(
    cloud: Path, out: Path, depth: int = 9, trim: float = 0.05, cams: Path | None = None
) -> None:
    """The work of ``raymvs mesh`` (also ``raymvs reconstruct --mesh``): CLOUD.ply -> MESH.ply,
    with a progress line and a one-line summary."""
    from ..core.console import RichProgress
    from ..io.ply import read_ply, write_mesh_ply
    from ..mvs.mesh import MIN_POINTS, estimate_normals, poisson_mesh

    if not cloud.exists():
        raise RaymvsError(f"{cloud}: point cloud not found")
    if not cloud.is_file():
        raise RaymvsError(f"{cloud}: not a file")
    check_mesh_output(out, cloud)
    t0 = time.perf_counter()
    data = read_ply(cloud)
    n = len(data["xyz"])
    if n == 0:
        raise RaymvsError(f"{cloud}: the point cloud is empty")
    if n < MIN_POINTS:
        raise RaymvsError(f"{cloud}: {n} points; a mesh needs at least {MIN_POINTS}")
    normals = data.get("normals")
    console.print(
        f"meshing {cloud.name}: {n:,} points{'' if normals is not None else ' (no normals)'}, "
        f"Poisson depth {depth}, trim {trim:g}",
        highlight=False,
    )
    default_work = cloud.with_name(cloud.stem + "_work")
    if cams is None and (default_work / "views.json").is_file():
        cams = default_work
    centres = None
    if normals is None and cams is not None:
        centres = camera_axes(cams)[0]
    with RichProgress() as progress:
        try:
            if normals is None:
                task = "estimating normals" + (
                    " (towards the cameras)" if centres is not None else ""
                )
                progress(task, 0, None)
                normals = estimate_normals(data["xyz"], centres)
                progress(task, 1, 1)
            mesh = poisson_mesh(
                data["xyz"], normals, data.get("rgb"), depth=depth, trim=trim, progress=progress
            )
        except RaymvsError as exc:
            raise RaymvsError(f"{cloud}: {exc}") from None
    comments = [f"raymvs mesh of {cloud.name}: Poisson depth {depth}, trim {trim:g}"]
    if cams is not None:  # `raymvs view MESH.ply` then looks from the photos, as for the cloud
        comments.append(f"{CAMERAS_COMMENT}{_relative_to(cams, out.absolute().parent)}")
    comments = [c if c.isascii() else c.encode("ascii", "replace").decode() for c in comments]
    write_mesh_ply(
        out, mesh.vertices, mesh.faces, rgb=mesh.colors, normals=mesh.normals, comments=comments
    )
    removed = mesh.faces_trimmed + mesh.faces_cropped
    console.print(
        f"wrote {out}: {len(mesh.vertices):,} vertices, {len(mesh.faces):,} faces "
        f"({removed:,} of Poisson's {mesh.faces_poisson:,} removed: {mesh.faces_trimmed:,} "
        f"low-density, {mesh.faces_cropped:,} outside the box) in "
        f"{time.perf_counter() - t0:.1f} s",
        highlight=False,
        soft_wrap=True,
    )
