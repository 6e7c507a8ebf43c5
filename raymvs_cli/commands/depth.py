"""``raymvs depth SOURCE --view NAME``: one depth map, with plots of the implicit field on rays.

SOURCE is a photo folder (SfM runs, or is reused, in a work folder), a ``raymvs reconstruct``
work folder, or an MVSNet scene. The depth settings are reconstruct's (the same preset and
``--set`` overrides, through ``mvs.predictor.predictor_options``), so the depth map is the one
reconstruct computes. Writes depth, coarse depth and confidence (PFM + PNG), with the NCC
refinement (on by default) also the depth it started from (``NAME_network.pfm``/``.png``: the
ray field's), and, per ``--ray X,Y``, a plot of the depth stage along the ray of the nearest
pixel that ran the ray stage (with the default ray stride every 5th pixel and row; ``--set
ray_stride=1`` for every pixel): the K SDF samples of the ray field, and the NCC refinement's
search there (the score of every depth it tried, the range it searched, the depth it took).
"""

from __future__ import annotations

from pathlib import Path

import click
import numpy as np

from ..core.console import RichProgress, console
from ..core.errors import RaymvsError
from ._config import build_config, config_options, network_options


def _parse_rays(ctx, param, values: tuple[str, ...]) -> list[tuple[float, float]]:
    rays = []
    for text in values:
        try:
            x, y = (float(v) for v in text.split(","))
        except ValueError:
            raise click.BadParameter(f"expected X,Y pixel coordinates, got {text!r}") from None
        rays.append((x, y))
    return rays


def _find_view(views, name: str) -> int:
    for i, v in enumerate(views):
        if name in (
            v.name,
            getattr(v.image_path, "name", None),
            getattr(v.image_path, "stem", None),
        ):
            return i
    shown = ", ".join(v.name for v in views[:8]) + (" ..." if len(views) > 8 else "")
    raise RaymvsError(f"no view named {name!r} (views: {shown})")


def kind_of_source(source: Path) -> str:
    """ "work" (has views.json), "mvsnet" (has cams/ and pair.txt) or "images"."""
    if (source / "views.json").is_file():
        return "work"
    if (source / "cams").is_dir() and (source / "pair.txt").is_file():
        return "mvsnet"
    return "images"


def nearest_ray_pixel(maps: dict[str, np.ndarray], u: int, v: int) -> tuple[int, int]:
    """The pixel nearest to (u, v) on which the ray stage ran (finite "ray_start"; the others
    were interpolated or skipped by the confidence gate), or (u, v) itself if none did."""
    ran = np.isfinite(maps["ray_start"]) if "ray_start" in maps else None
    if ran is None or ran[v, u] or not ran.any():
        return u, v
    ys, xs = np.nonzero(ran)
    k = int(np.argmin((xs - u) ** 2 + (ys - v) ** 2))
    return int(xs[k]), int(ys[k])


def plot_ray(
    path: Path,
    maps: dict[str, np.ndarray],
    pixel: tuple[int, int],
    title: str,
    gt_depth: float | None = None,
    ncc_profile: tuple[np.ndarray, np.ndarray] | None = None,
) -> None:
    """Plot the K SDF samples along the ray of network pixel (u, v) vs depth and, given, the
    NCC refinement's profile there (``ncc_profile``: the depths tried and their scores, on a
    second axis), atomically."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from ..io.atomic import atomic_write
    from ..models.ray_field import normalized_positions

    u, v = pixel
    has_ray = "ray_start" in maps and "ray_end" in maps
    fig, ax = plt.subplots(figsize=(6.4, 4.0), dpi=100)
    if has_ray:
        start, end = float(maps["ray_start"][v, u]), float(maps["ray_end"][v, u])
        if "sdf" in maps:
            import torch

            K = maps["sdf"].shape[0]
            x = normalized_positions(K, torch.zeros(1, dtype=torch.float64))[0].numpy()
            depths = start + x * (end - start)
            sdf = maps["sdf"][:, v, u]
            ax.plot(depths, sdf, "o-", color="tab:blue", label=f"SDF ({K} samples)")
        ax.axvspan(start, end, color="tab:blue", alpha=0.06, label="ray segment")
    ax.axhline(0.0, color="grey", lw=0.8)
    handles = []
    if ncc_profile is not None:
        depths, scores = ncc_profile
        ax2 = ax.twinx()
        shown = scores > -1  # -1: nothing comparable, or a flat window
        handles += ax2.plot(
            depths[shown], scores[shown], "s-", ms=3, color="tab:cyan", label="NCC search score"
        )
        ax2.axvspan(depths[0], depths[-1], color="tab:cyan", alpha=0.05)
        ax2.set_ylim(-1.05, 1.05)
        ax2.set_ylabel("NCC (mean of the best sources)")
    lines = [
        ("depth", "tab:red", "-", "predicted depth"),
        ("depth_network", "tab:brown", "-", "network depth (where the NCC refinement started)"),
        ("depth_sdf", "tab:purple", ":", "SDF zero crossing"),
        ("coarse_depth", "tab:orange", "--", "coarse depth"),
    ]
    for key, colour, style, label in lines:
        if key in maps:
            ax.axvline(float(maps[key][v, u]), color=colour, ls=style, label=label)
    if gt_depth is not None and gt_depth > 0:
        ax.axvline(gt_depth, color="tab:green", ls="-.", label="GT depth")
    ax.set_xlabel("depth along the ray (camera z)")
    ax.set_ylabel("normalised SDF")
    ax.set_title(title)
    got, names = ax.get_legend_handles_labels()
    ax.legend(got + handles, names + [h.get_label() for h in handles], fontsize=8, loc="best")
    fig.tight_layout()
    with atomic_write(path) as tmp:
        fig.savefig(tmp, format="png")
    plt.close(fig)


def ncc_searches_at(ref, srcs, maps, pixels, config, device) -> list[tuple[np.ndarray, np.ndarray]]:
    """The NCC refinement's search at each network pixel (u, v) of ``pixels`` of ``ref``'s depth
    map: the depths it tried around the network's depth and their scores
    (``mvs.ncc_refine.ncc_profile_at``), the photos read once for all of them."""
    import torch

    from ..models.cost_volume import hypothesis_interval
    from ..mvs.depth import load_image
    from ..mvs.ncc_refine import INTERVAL_PLANES, ncc_profile_at

    h, w = maps["depth"].shape
    views = [ref, *srcs]
    images = np.stack([load_image(v, w, h) for v in views]).astype(np.float32) / 255.0
    K = np.stack([v.resized(w, h).K for v in views]).astype(np.float32)
    T = np.stack([v.cam_from_world for v in views]).astype(np.float32)
    depth = torch.from_numpy(maps["depth_network"])
    lo, hi = torch.tensor([ref.depth_min]), torch.tensor([ref.depth_max])
    interval = hypothesis_interval(depth[None], lo, hi, INTERVAL_PLANES, config.depth.depth_spacing)
    args = (
        torch.from_numpy(images.transpose(0, 3, 1, 2)).to(device),
        torch.from_numpy(K).to(device),
        torch.from_numpy(T).to(device),
        depth.to(device),
        interval[0].to(device),
    )
    profiles = []
    with torch.inference_mode():
        for pixel in pixels:
            depths, scores = ncc_profile_at(*args, pixel, config.depth.ncc_options())
            profiles.append((depths.cpu().numpy(), scores.cpu().numpy()))
    return profiles


@click.command("depth")
@click.argument("source", type=click.Path(path_type=Path))
@click.option(
    "--view",
    "view_name",
    required=True,
    help="Name of the reference view (image file name or stem).",
)
@click.option(
    "--out",
    "out_dir",
    type=click.Path(path_type=Path),
    help="Output folder (default: depth_<VIEW> in the current folder).",
)
@click.option(
    "--ray",
    "rays",
    multiple=True,
    callback=_parse_rays,
    metavar="X,Y",
    help="Plot the implicit field along the ray of this pixel of the photo (repeatable).",
)
@click.option(
    "--work",
    type=click.Path(path_type=Path),
    help="Work folder for SfM when SOURCE is a photo folder (default: SOURCE + '_work').",
)
@network_options
@click.option(
    "--ncc-refine/--no-ncc-refine",
    default=True,
    show_default=True,
    help="Refine the network's depth by an NCC search along each ray, as reconstruct.",
)
@click.option(
    "--masks",
    "masks_dir",
    type=click.Path(path_type=Path),
    metavar="DIR",
    help="One mask per photo, as for reconstruct: no depth where the mask is zero (a work "
    "folder uses the masks of its reconstruct run).",
)
@config_options
def command(
    source: Path,
    view_name: str,
    out_dir: Path | None,
    rays: list[tuple[float, float]],
    work: Path | None,
    weights: Path | None,
    device: str,
    max_size: int | None,
    num_src: int | None,
    ncc_refine: bool,
    preset_name: str,
    settings: tuple[str, ...],
    masks_dir: Path | None,
) -> None:
    """Predict the depth map of one view of SOURCE and plot the 1D implicit field on rays.

    The depth is computed exactly as reconstruct computes it with the same preset and --set
    overrides; ray plots show the nearest pixel on which the ray stage ran.
    """
    from ..cameras import prepare_views
    from ..inputs import check_writable, input_masks
    from ..io.lock import folder_lock
    from ..io.masks import read_mask, resize_mask
    from ..io.pfm import read_pfm
    from ..io.workdir import load_prepared
    from ..mvs.depth import depth_view, infer_view, mask_maps, write_maps
    from ..mvs.predictor import default_predictor, predictor_options, resolve_device
    from ..pipeline import stage_configs
    from ..sfm import photo_sizes

    if not source.exists():
        raise RaymvsError(f"{source}: not found")
    out_dir = out_dir if out_dir is not None else Path(f"depth_{view_name}")
    check_writable(out_dir, "output folder", is_dir=True)
    kind = kind_of_source(source)
    photo_masks = None
    if masks_dir is not None:
        if kind == "work":
            raise RaymvsError(
                f"{source}: a work folder uses the masks of its reconstruct run; for --masks "
                "give the photo folder (with --work) or the MVSNet scene"
            )
        photo_masks = input_masks(
            source if kind == "images" else None,
            masks_dir,
            mvsnet_scene=source if kind == "mvsnet" else None,
        )
    dev = resolve_device(device)
    config = build_config(
        preset_name, settings, max_size=max_size, num_src=num_src, ncc_refine=ncc_refine
    )
    config = stage_configs(config, video=False)
    max_size, num_src = config.depth.max_size, config.view_selection.num_src
    predictor = default_predictor(weights, dev, **predictor_options(config))

    if kind == "work":
        work_dir = source
        prepared = load_prepared(source)
    else:
        work_dir = work if work is not None else source.with_name(source.name + "_work")
        with folder_lock(work_dir, "work folder"), RichProgress() as progress:
            prepared = prepare_views(
                source if kind == "images" else None,
                work_dir,
                config,
                mvsnet_scene=source if kind == "mvsnet" else None,
                device=dev,
                progress=progress,
                masks=photo_masks,
            )
    i = _find_view(prepared.views, view_name)
    ref = prepared.views[i]
    srcs = [prepared.views[j] for j, _ in prepared.pairs.get(i, [])[:num_src]]
    if not srcs:
        raise RaymvsError(f"view {ref.name} has no source views")
    with folder_lock(out_dir, "output folder"):
        with console.status(f"depth of {ref.name} from {len(srcs)} source views"):
            maps = infer_view(ref, srcs, predictor, dev, max_size)
        if ref.name in prepared.masks:  # no depth outside the view's mask, as reconstruct
            h, w = maps["depth"].shape
            maps = mask_maps(maps, resize_mask(read_mask(prepared.masks[ref.name]), w, h))
        dv = depth_view(ref, maps["depth"])
        write_maps(out_dir, ref.name, dv, maps, png=True, extras=("coarse_depth", "depth_network"))

    gt = None
    if i in prepared.gt_depth_paths and prepared.gt_depth_paths[i].is_file():
        gt = read_pfm(prepared.gt_depth_paths[i])
    # --ray is in the photo's pixels; SfM may have undistorted the photo to a smaller view
    pw, ph = photo_sizes(work_dir).get(ref.name, (ref.width, ref.height)) if rays else (0, 0)
    plots = []
    for x, y in rays:
        if not (-0.5 <= x < pw - 0.5 and -0.5 <= y < ph - 0.5):
            raise RaymvsError(f"--ray {x:g},{y:g} is outside the {pw}x{ph} photo")
        sx, sy = dv.width / pw, dv.height / ph  # depth-map pixels per photo pixel
        u0 = int(np.clip(round((x + 0.5) * sx - 0.5), 0, dv.width - 1))
        v0 = int(np.clip(round((y + 0.5) * sy - 0.5), 0, dv.height - 1))
        u, v = nearest_ray_pixel(maps, u0, v0)
        gt_value = None
        if gt is not None:  # at the plotted pixel's centre in the photo
            px, py = (u + 0.5) / sx - 0.5, (v + 0.5) / sy - 0.5
            gy = int(np.clip(round((py + 0.5) * gt.shape[0] / ph - 0.5), 0, gt.shape[0] - 1))
            gx = int(np.clip(round((px + 0.5) * gt.shape[1] / pw - 0.5), 0, gt.shape[1] - 1))
            gt_value = float(gt[gy, gx])
        path = out_dir / f"{ref.name}_ray_{x:g}_{y:g}.png"
        title = f"{ref.name}: ray at pixel ({x:g}, {y:g})"
        if (u, v) != (u0, v0):
            title += f", nearest ray-stage pixel ({u}, {v}) of {dv.width}x{dv.height}"
        plots.append((path, (u, v), title, gt_value))
    profiles: list = [None] * len(plots)
    if plots and "depth_network" in maps and config.depth.ncc_refine:
        profiles = ncc_searches_at(ref, srcs, maps, [p[1] for p in plots], config, dev)
    for (path, pixel, title, gt_value), profile in zip(plots, profiles, strict=True):
        plot_ray(path, maps, pixel, title, gt_value, profile)
    console.print(
        f"[bold]{ref.name}[/]: depth {dv.width}x{dv.height} from {len(srcs)} sources -> {out_dir}"
        + (f" ({len(rays)} ray plot(s))" if rays else "")
    )
