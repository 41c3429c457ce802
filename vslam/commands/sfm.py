"""`vslam sfm IMAGES_DIR --out DIR [--matching hybrid|...|exhaustive] [--mapper global|incremental]
[--camera-params fx,fy,cx,cy | --camera-file K.txt] [--intrinsics fixed|refine]`."""

from __future__ import annotations

from pathlib import Path
from typing import Annotated

import typer

from vslam.commands.common import fail, setup_logging


def sfm(
    images_dir: Annotated[Path, typer.Argument(help="Folder of images (searched recursively).")],
    out: Annotated[Path, typer.Option("--out", "-o", help="Output folder.")],
    camera_model: Annotated[
        str | None,
        typer.Option(
            help="COLMAP camera model: SIMPLE_RADIAL, PINHOLE, OPENCV, ... (default "
            "SIMPLE_RADIAL; PINHOLE with known intrinsics)."
        ),
    ] = None,
    matching: Annotated[
        str,
        typer.Option(
            help="hybrid (next images plus the most similar by retrieval) | sequential (next "
            "images only) | retrieval | exhaustive (every pair)"
        ),
    ] = "hybrid",
    mapper: Annotated[
        str,
        typer.Option(
            help="global (GLOMAP; no progress while it runs; the incremental mapper runs too "
            "when it fails or leaves images out) | incremental (COLMAP's alone, the old default)"
        ),
    ] = "global",
    camera_params: Annotated[
        str | None,
        typer.Option(help="Known intrinsics fx,fy,cx,cy in pixels (one camera for all images)."),
    ] = None,
    camera_file: Annotated[
        Path | None,
        typer.Option(help="Known intrinsics as a 3x3 K matrix text file (3 rows of 3 numbers)."),
    ] = None,
    intrinsics: Annotated[
        str | None,
        typer.Option(
            help="With known intrinsics: fixed (default; never refined) | refine (focal length "
            "and distortion refined)."
        ),
    ] = None,
    refine_principal_point: Annotated[
        bool | None,
        typer.Option(
            "--refine-principal-point/--keep-principal-point",
            help="Refine the principal point too (COLMAP keeps it at the image centre), or keep "
            "it. Default: refined when the intrinsics are estimated for shared cameras, kept "
            "with known intrinsics or --camera-mode per_image.",
            show_default=False,
        ),
    ] = None,
    max_image_size: Annotated[
        int, typer.Option(min=100, help="Longer image side for feature extraction, px.")
    ] = 1600,
    max_features: Annotated[int, typer.Option(min=100, help="SIFT features per image.")] = 8192,
    first_octave: Annotated[
        int,
        typer.Option(
            min=-1,
            max=1,
            help="SIFT's first octave: 0 at the image's size, -1 at twice it (COLMAP's default; "
            "finer features, about 4x slower extraction).",
        ),
    ] = 0,
    camera_mode: Annotated[
        str,
        typer.Option(
            help="auto (one shared camera for images of one size and EXIF camera; one per "
            "group otherwise) | single | per_image"
        ),
    ] = "auto",
    model_format: Annotated[
        str, typer.Option(help="COLMAP model files: binary | text | both.")
    ] = "binary",
    seed: Annotated[int, typer.Option(help="Random seed (repeatable runs).")] = 0,
    progress: Annotated[bool, typer.Option(help="Show a progress bar.")] = True,
    verbose: Annotated[bool, typer.Option("--verbose", "-v")] = False,
) -> None:
    """Reconstruct cameras and points from the photos in IMAGES_DIR (pycolmap SfM).

    Writes trajectory_tum.txt, trajectory_kitti.txt, map.ply, the COLMAP model (OUT/sparse/0)
    and summary.json to OUT. Exits with status 3 when not every image registered.
    """
    from vslam.io.intrinsics import IntrinsicsError, parse_camera_params, read_k_file
    from vslam.sfm import SfmError, run_sfm

    setup_logging(verbose)
    if camera_params is not None and camera_file is not None:
        raise fail("give --camera-params or --camera-file, not both")
    try:
        known = (
            parse_camera_params(camera_params)
            if camera_params is not None
            else read_k_file(camera_file)
            if camera_file is not None
            else None
        )
    except IntrinsicsError as exc:
        flag = "--camera-params" if camera_params is not None else "--camera-file"
        raise fail(f"{flag}: {exc}") from None
    bar = None
    callback = None
    if progress:
        from tqdm import tqdm

        bar = tqdm(total=100, unit="%", desc="sfm", bar_format="{desc}: {percentage:3.0f}%|{bar}|")

        def callback(stage: str, fraction: float) -> None:
            bar.set_description(f"sfm {stage}")
            bar.update(round(100 * fraction) - bar.n)

    try:
        summary = run_sfm(
            images_dir,
            out,
            matching=matching,  # type: ignore[arg-type]
            mapper=mapper,  # type: ignore[arg-type]
            camera_model=camera_model,
            camera_params=known,
            intrinsics=intrinsics,  # type: ignore[arg-type]
            refine_principal_point=refine_principal_point,
            progress=callback,
            camera_mode=camera_mode,  # type: ignore[arg-type]
            max_image_size=max_image_size,
            max_num_features=max_features,
            first_octave=first_octave,
            model_format=model_format,  # type: ignore[arg-type]
            seed=seed,
        )
    except SfmError as exc:
        raise fail(str(exc)) from None
    except OSError as exc:
        raise fail(f"cannot write results to {out}: {exc}") from None
    finally:
        if bar is not None:
            bar.close()
    err = summary.get("mean_reprojection_error_px")
    typer.echo(
        f"{summary['status']}: {summary['registered_images']}/{summary['total_images']} images "
        f"registered, {summary.get('points3D', 0)} points, mean reprojection error "
        f"{'n/a' if err is None else f'{err:.3f} px'}, {summary['timings_s']['total']:.1f} s"
    )
    cam = summary["camera"]
    typer.echo(
        f"{summary['mapper']} mapper; {cam['num_cameras']} camera(s) ({cam['mode']}), "
        f"{cam['model']}, intrinsics {cam['intrinsics']}"
        + (", principal point refined" if cam.get("refine_principal_point") else "")
    )
    fallback = summary.get("mapper_fallback")
    if fallback:
        typer.echo(
            f"note: {fallback['reason']}; the incremental mapper registered "
            f"{fallback['incremental_registered']}: kept the {fallback['kept']} model",
            err=True,
        )
    if not summary["complete"]:
        typer.echo(f"warning: {summary['message']}", err=True)
    typer.echo(f"wrote {out}/")
    if not summary["complete"]:
        raise typer.Exit(3)


def register(app: typer.Typer) -> None:
    """Add the `sfm` command to the `vslam` CLI."""
    app.command("sfm")(sfm)
