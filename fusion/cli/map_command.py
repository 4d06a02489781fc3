"""``g2s map``: satellite maps for the other commands; ``g2s map fetch`` builds a GeoTIFF from XYZ tiles."""

from __future__ import annotations

from pathlib import Path
from typing import Annotated, Any

import typer

from fusion.cli.commands import _clear_errors
from fusion.cli.progress import progress_reporter
from sequences.map_fetch import FetchConfig

map_app = typer.Typer(
    add_completion=False,
    no_args_is_help=True,
    pretty_exceptions_enable=False,
    rich_markup_mode=None,
    help="Satellite maps: fetch one from XYZ tiles.",
)

MAP_HELP = "Satellite maps: build a GeoTIFF from XYZ tiles of a server you choose."
DEFAULT_MARGIN_M = 100.0  # map margin around a drive's positions (metres)
_FETCH = FetchConfig()


def _fetch_interrupted(cache: Path | None = None, **_: Any) -> str:
    kept = f"the tiles fetched so far are in {cache} and the same command goes on from them" if cache else "no tiles were kept (no --cache)"
    return f"no map was written; {kept}"


@map_app.command("fetch")
@_clear_errors(_fetch_interrupted)
def fetch(
    url: Annotated[
        str,
        typer.Option(
            help="Tile URL template with {z}, {x}, {y} (XYZ / slippy-map tiles, Web Mercator, 256 px), e.g. "
            "'https://tiles.example.org/{z}/{x}/{y}.png'. No provider is built in: where tiles come from, and whether "
            "their licence allows this use, is your choice."
        ),
    ],
    zoom: Annotated[
        int, typer.Option(min=0, max=30, help="Tile zoom level (18: 0.60 m/px in EPSG:3857, 0.40 m/px on the ground at lat 48).")
    ],
    out: Annotated[Path, typer.Option(help="The GeoTIFF to write (EPSG:3857, RGB, tiled, deflate).")],
    log: Annotated[Path | None, typer.Option(help="Take the bounds from this drive log's positions (priors, else ground truth).")] = None,
    margin_m: Annotated[float, typer.Option(min=0.0, help="With --log: metres added around the drive's positions.")] = DEFAULT_MARGIN_M,
    bounds: Annotated[str | None, typer.Option(help="WEST,SOUTH,EAST,NORTH in WGS84 degrees (instead of --log).")] = None,
    cache: Annotated[
        Path | None,
        typer.Option(help="Keep the tiles in this folder; a second run over the same area fetches nothing (default: none kept)."),
    ] = None,
    attribution: Annotated[
        str | None, typer.Option(help="Attribution text the tiles' licence asks for; stored in the GeoTIFF's metadata.")
    ] = None,
    max_tiles: Annotated[
        int, typer.Option(min=1, help="Refuse a request of more tiles than this, before fetching any.")
    ] = _FETCH.max_tiles,
    min_interval_s: Annotated[
        float, typer.Option(min=0.0, help="Least seconds between two requests (be polite to the server).")
    ] = _FETCH.min_interval_s,
    retries: Annotated[int, typer.Option(min=0, help="Further tries after a transient failure (HTTP 429/5xx, timeout).")] = _FETCH.retries,
    backoff_s: Annotated[float, typer.Option(min=0.0, help="Seconds before the first retry, doubled each time.")] = _FETCH.backoff_s,
    timeout_s: Annotated[float, typer.Option(min=0.1, help="Seconds to wait for one response.")] = _FETCH.timeout_s,
) -> None:
    """Fetch XYZ tiles over an area and mosaic them into a georeferenced GeoTIFF (EPSG:3857).

    Give the area as --bounds, or as --log plus --margin-m. Tiles are asked for one at a time, at most one per
    --min-interval-s, with a User-Agent naming g2s-refine; nothing is downloaded beyond the tiles of the area.
    """
    from fusion import __version__
    from sequences.map_fetch import LonLatBounds, bounds_around_positions, drive_positions, fetch_map

    if (log is None) == (bounds is None):
        raise ValueError("give the map's area as either --log LOG (with --margin-m) or --bounds W,S,E,N, not both or neither")
    if log is not None:
        from sequences.logs import open_log

        drive = open_log(log)
        positions, source = drive_positions(drive)
        area = bounds_around_positions(drive.local_frame, positions, margin_m)
        w, s, e, n = area.west_deg, area.south_deg, area.east_deg, area.north_deg
        typer.echo(f"bounds {w:.6f},{s:.6f},{e:.6f},{n:.6f}: the {source} of {drive.name} and {margin_m:g} m around them")
    else:
        area = LonLatBounds.parse(bounds)
    config = FetchConfig(
        min_interval_s=min_interval_s,
        retries=retries,
        backoff_s=backoff_s,
        timeout_s=timeout_s,
        max_tiles=max_tiles,
        user_agent=f"g2s-refine/{__version__} (python-urllib; map fetch)",
    )
    result = fetch_map(out, area, url, zoom, cache, attribution, config, progress_reporter())
    typer.echo(result.describe())
    if not attribution:
        typer.secho(
            "warning: no --attribution given; most tile licences ask for one with every use of the map", fg=typer.colors.YELLOW, err=True
        )
