"""Map, box and tree-table files of the DBH package.

* Maps: PLY and PCD (open3d), LAS and LAZ (laspy with lazrs), XYZ text
  (``.xyz``, ``.txt``, ``.csv``: the first three columns, whitespace or commas,
  ``#`` comments). Non-finite points are dropped and counted; an empty map is
  an ``InputError``. A binary PLY may carry a ``hits`` vertex property (treeslam's
  map: how many returns each 2 cm voxel's one point stands for), read as the
  points' fit weights (``MapCloud.weights``).
* Boxes: CSV ``tree_id,xmin,ymin,zmin,xmax,ymax,zmax`` (metres, header line).
* Trees: ``trees.csv``, one row per tree, columns in ``TREES_COLUMNS`` order,
  then any extra columns (e.g. ``landmark_id``, ``n_observations`` added by the
  SLAM back end). ``cylinder_diameters_m`` holds the sub-slice diameters
  separated by ``;``. Numbers are metres; NaN is written as an empty field.
"""

from __future__ import annotations

import csv
import math
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from dbh.estimate import TreeBox, TreeDbh
from treeslam.errors import InputError

MAP_SUFFIXES = (".ply", ".pcd", ".las", ".laz", ".xyz", ".txt", ".csv")

TREES_COLUMNS = (
    "tree_id",
    "x",
    "y",
    "z_ground",
    "dbh_m",
    "dbh_sigma_m",
    "n_points",
    "status",
    "reason",
    "rms_m",
    "axis_x",
    "axis_y",
    "axis_z",
    "cylinder_diameters_m",
)
"""Column order of ``trees.csv``; extra columns follow these."""

REQUIRED_TREE_COLUMNS = ("tree_id", "x", "y", "dbh_m", "status")
BOX_COLUMNS = ("tree_id", "xmin", "ymin", "zmin", "xmax", "ymax", "zmax")


@dataclass(frozen=True)
class MapCloud:
    """A map's finite points ``(N, 3)`` float64 metres and how many non-finite ones were dropped; ``weights (N,)``
    the PLY's ``hits`` per point when it has them (the DBH fit weights by them), else None."""

    points: np.ndarray
    n_dropped: int
    path: Path
    weights: np.ndarray | None = None


PLY_HITS = "hits"
"""The PLY vertex property holding each map point's hit count."""
_PLY_TYPES = {"char": "i1", "uchar": "u1", "int8": "i1", "uint8": "u1", "short": "i2", "ushort": "u2", "int16": "i2",
              "uint16": "u2", "int": "i4", "uint": "u4", "int32": "i4", "uint32": "u4", "float": "f4", "float32": "f4",
              "double": "f8", "float64": "f8"}


def _ply_with_hits(path: Path) -> np.ndarray | None:
    """The vertices of a binary little-endian PLY with a ``hits`` property as a structured array, else None
    (other PLYs are open3d's to read)."""
    with open(path, "rb") as fh:
        head = fh.read(4096)
        end = head.find(b"end_header\n")
        if not head.startswith(b"ply") or end < 0:
            return None
        lines = head[:end].decode("ascii", "replace").splitlines()
        if "format binary_little_endian 1.0" not in lines:
            return None
        n, fields, in_vertex = 0, [], False
        for line in lines:
            words = line.split()
            if words[:1] == ["element"]:
                if in_vertex:
                    break  # only the vertex element (the first) is read
                in_vertex, n = words[1] == "vertex", int(words[2])
            elif words[:1] == ["property"] and in_vertex:
                if words[1] == "list" or words[1] not in _PLY_TYPES:
                    return None
                fields.append((words[2], "<" + _PLY_TYPES[words[1]]))
        names = [f[0] for f in fields]
        if PLY_HITS not in names or not {"x", "y", "z"} <= set(names):
            return None
        fh.seek(end + len("end_header\n"))
        vertices = np.fromfile(fh, dtype=np.dtype(fields), count=n)
    if len(vertices) != n:
        raise InputError(f"{path}: the PLY holds {len(vertices)} of its {n} vertices")
    return vertices


def read_map(path: str | Path) -> MapCloud:
    """Read a point-cloud map (PLY, PCD, LAS/LAZ, XYZ); raise ``InputError`` when missing, unreadable or empty."""
    path = Path(path)
    if not path.is_file():
        raise InputError(f"map file not found: {path}")
    suffix = path.suffix.lower()
    if suffix not in MAP_SUFFIXES:
        raise InputError(f"{path}: unknown map format {suffix!r}; expected one of {', '.join(MAP_SUFFIXES)}")
    if path.stat().st_size == 0:
        raise InputError(f"{path}: the file is empty")
    weights = None
    try:
        vertices = _ply_with_hits(path) if suffix == ".ply" else None
        if vertices is not None:
            points = np.column_stack([vertices[k].astype(float) for k in ("x", "y", "z")])
            weights = vertices[PLY_HITS].astype(float)
        elif suffix in (".ply", ".pcd"):
            import open3d as o3d

            cloud = o3d.io.read_point_cloud(str(path))
            points = np.asarray(cloud.points, dtype=float)
        elif suffix in (".las", ".laz"):
            import laspy

            las = laspy.read(str(path))
            points = np.column_stack([np.asarray(las.x, float), np.asarray(las.y, float), np.asarray(las.z, float)])
        else:
            points = _read_xyz(path)
    except InputError:
        raise
    except Exception as exc:  # any reader's failure on a malformed file is the user's input
        raise InputError(f"{path}: cannot read the map ({exc.__class__.__name__}: {exc})") from None
    points = np.asarray(points, float).reshape(-1, 3) if points.size else np.zeros((0, 3))
    finite = np.all(np.isfinite(points), axis=1)
    if weights is not None:
        finite &= np.isfinite(weights) & (weights > 0)
    n_dropped = int((~finite).sum())
    points = points[finite]
    weights = None if weights is None else weights[finite]
    if len(points) == 0:
        extra = f" ({n_dropped} non-finite points dropped)" if n_dropped else ""
        raise InputError(f"{path}: the map holds no points{extra}")
    return MapCloud(points, n_dropped, path, weights)


def _read_xyz(path: Path) -> np.ndarray:
    text = path.read_text(errors="replace")
    delimiter = "," if "," in text.split("\n", 1)[0] or "," in text[:4096] else None
    rows = []
    for number, line in enumerate(text.splitlines(), 1):
        line = line.split("#", 1)[0].strip()
        if not line:
            continue
        fields = line.split(delimiter) if delimiter else line.split()
        try:
            rows.append([float(f) for f in fields[:3]])
        except ValueError:
            if not rows and number == 1:  # a header line
                continue
            raise InputError(f"{path}:{number}: not a number in {line[:60]!r}") from None
        if len(rows[-1]) < 3:
            raise InputError(f"{path}:{number}: expected x y z, found {len(rows[-1])} values")
    return np.array(rows, float).reshape(-1, 3)


def write_map_ply(path: str | Path, points: np.ndarray, hits: np.ndarray | None = None) -> None:
    """Write points (N, 3) as a binary PLY (float32 x, y, z), the architecture's map format; with ``hits (N,)``
    (each point's voxel hit count, 1..65535) also a ``ushort hits`` property, which open3d and other readers skip."""
    points = np.asarray(points, np.float32).reshape(-1, 3)
    extra = "" if hits is None else f"property ushort {PLY_HITS}\n"
    header = (
        "ply\nformat binary_little_endian 1.0\n"
        f"element vertex {len(points)}\nproperty float x\nproperty float y\nproperty float z\n{extra}end_header\n"
    )
    if hits is None:
        body = points.astype("<f4").tobytes()
    else:
        hits = np.asarray(hits).reshape(-1)
        if len(hits) != len(points):
            raise InputError(f"{len(hits)} hit counts for {len(points)} points")
        vertices = np.empty(len(points), np.dtype([("x", "<f4"), ("y", "<f4"), ("z", "<f4"), (PLY_HITS, "<u2")]))
        vertices["x"], vertices["y"], vertices["z"] = points.T
        vertices[PLY_HITS] = np.clip(hits, 1, np.iinfo(np.uint16).max)
        body = vertices.tobytes()
    with open(path, "wb") as fh:
        fh.write(header.encode("ascii"))
        fh.write(body)


def _csv_rows(path: str | Path, required: tuple[str, ...], what: str) -> tuple[Path, list[str], list[tuple[int, list[str]]]]:
    """The header and the non-blank rows (with their line numbers) of a CSV file.

    A missing or empty file, or a missing required column, raises ``InputError`` naming the file.
    """
    path = Path(path)
    if not path.is_file():
        raise InputError(f"{what} file not found: {path}")
    with open(path, newline="") as fh:
        reader = csv.reader(fh)
        header = next(reader, None)
        if header is None:
            raise InputError(f"{path}: the {what} file is empty")
        header = [h.strip() for h in header]
        missing = [c for c in required if c not in header]
        if missing:
            raise InputError(f"{path}: missing column(s) {', '.join(missing)}; expected {','.join(required)}")
        rows = [(n, row) for n, row in enumerate(reader, 2) if row and any(f.strip() for f in row)]
    return path, header, rows


def read_boxes(path: str | Path) -> list[TreeBox]:
    """Boxes CSV ``tree_id,xmin,ymin,zmin,xmax,ymax,zmax``; malformed rows raise ``InputError`` with the line."""
    path, header, rows = _csv_rows(path, BOX_COLUMNS, "boxes")
    where = [header.index(c) for c in BOX_COLUMNS]
    boxes, seen = [], set()
    for line_number, row in rows:
        try:
            values = [row[i].strip() for i in where]
            tree_id = int(values[0])
            coords = [float(v) for v in values[1:]]
        except (IndexError, ValueError):
            raise InputError(f"{path}:{line_number}: malformed box row {','.join(row)[:80]!r}") from None
        if not all(math.isfinite(v) for v in coords):
            raise InputError(f"{path}:{line_number}: box {tree_id} has a non-finite coordinate")
        xmin, ymin, zmin, xmax, ymax, zmax = coords
        if xmin >= xmax or ymin >= ymax or zmin >= zmax:
            raise InputError(f"{path}:{line_number}: box {tree_id} has a min not below its max")
        if tree_id in seen:
            raise InputError(f"{path}:{line_number}: tree_id {tree_id} appears twice")
        seen.add(tree_id)
        boxes.append(TreeBox(tree_id, xmin, ymin, zmin, xmax, ymax, zmax))
    if not boxes:
        raise InputError(f"{path}: the boxes file has a header but no boxes")
    return boxes


def write_boxes(path: str | Path, boxes: list[TreeBox]) -> None:
    """Write boxes in the ``read_boxes`` format."""
    with open(path, "w", newline="") as fh:
        writer = csv.writer(fh)
        writer.writerow(BOX_COLUMNS)
        for b in boxes:
            writer.writerow([b.tree_id, *(f"{v:.4f}" for v in (b.xmin, b.ymin, b.zmin, b.xmax, b.ymax, b.zmax))])


def _fmt(value) -> str:
    if isinstance(value, (float, np.floating)):
        return "" if not math.isfinite(value) else f"{float(value):.5f}"
    return str(value)


def write_trees_csv(path: str | Path, trees: list[TreeDbh], extra_columns: list[str] | None = None) -> Path:
    """Write ``trees.csv``: ``TREES_COLUMNS`` then the extra columns (from each tree's ``extra`` dict)."""
    path = Path(path)
    extras = list(extra_columns or [])
    for t in trees:
        for key in t.extra:
            if key not in extras and key not in TREES_COLUMNS:
                extras.append(key)
    with open(path, "w", newline="") as fh:
        writer = csv.writer(fh)
        writer.writerow([*TREES_COLUMNS, *extras])
        for t in trees:
            diameters = ";".join(_fmt(d) for d in t.cylinder_diameters_m)
            writer.writerow([
                t.tree_id, _fmt(t.x), _fmt(t.y), _fmt(t.z_ground), _fmt(t.dbh_m), _fmt(t.dbh_sigma_m), t.n_points,
                t.status, t.reason, _fmt(t.rms_m), *(_fmt(v) for v in t.axis), diameters,
                *(_fmt(t.extra.get(k, "")) for k in extras),
            ])
    return path


@dataclass(frozen=True)
class TreeTable:
    """Columns of a trees (or truth) CSV: numbers as float arrays (NaN when empty), text as lists."""

    columns: dict
    path: Path

    def __len__(self) -> int:
        return len(next(iter(self.columns.values()))) if self.columns else 0

    def __getitem__(self, name: str):
        return self.columns[name]

    def __contains__(self, name: str) -> bool:
        return name in self.columns


TEXT_COLUMNS = {"status", "reason", "species", "cylinder_diameters_m"}


def _read_table(path: str | Path, required: tuple[str, ...], what: str) -> TreeTable:
    path, header, rows = _csv_rows(path, required, what)
    data = {h: [] for h in header}
    for line_number, row in rows:
        if len(row) != len(header):
            raise InputError(f"{path}:{line_number}: {len(row)} fields, the header has {len(header)}")
        for h, value in zip(header, row):
            data[h].append(value.strip())
    columns = {}
    for h, values in data.items():
        if h in TEXT_COLUMNS:
            columns[h] = values
            continue
        try:
            columns[h] = np.array([float(v) if v else np.nan for v in values], float)
        except ValueError:
            if h in required:
                bad = next(i for i, v in enumerate(values) if not _is_number(v))
                raise InputError(f"{path}:{bad + 2}: column {h} holds {values[bad]!r}, not a number") from None
            columns[h] = values
    if "tree_id" in columns and np.any(~np.isfinite(columns["tree_id"])):
        bad = int(np.nonzero(~np.isfinite(columns["tree_id"]))[0][0])
        raise InputError(f"{path}:{bad + 2}: empty tree_id")
    return TreeTable(columns, path)


def _is_number(v: str) -> bool:
    try:
        float(v)
        return True
    except ValueError:
        return False


def read_trees_csv(path: str | Path) -> TreeTable:
    """Read a ``trees.csv`` (ours or the SLAM back end's, extra columns kept)."""
    return _read_table(path, REQUIRED_TREE_COLUMNS, "trees")


TRUTH_COLUMNS = ("tree_id", "species", "x", "y", "z_ground", "dbh_m", "lean_deg")


def read_truth_csv(path: str | Path) -> TreeTable:
    """Read the simulator's ``truth/trees.csv`` (``tree_id,species,x,y,z_ground,dbh_m,lean_deg``)."""
    return _read_table(path, ("tree_id", "x", "y", "dbh_m"), "truth")
