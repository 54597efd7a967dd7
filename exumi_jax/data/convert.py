"""Import datasets written by UMI and the reference exUMI pipeline; export to UMI's layout.

Both are zarr v2 replay buffers (often ``.zarr.zip``, images JPEG-XL via ``imagecodecs``).
Differences handled here:

- the reference exUMI pipeline stores ``data/tactile_combined`` as [darker, brighter, grey];
  ours is [grey, brighter, darker] (docs/design.md). Import detects the order (``auto``: from the
  attributes, else from the data: the grey channel is the bright one) and reverses it; export
  with ``format=umi`` writes the reference order back. The conversion is recorded in attrs.
- UMI datasets have no ``timestamp``; import synthesises ``i / fps`` per episode and says so.
- UMI datasets have no tactile images; the imported store then requires only the keys it has.
- UMI reads ``robot0_demo_start_pose`` / ``robot0_demo_end_pose`` ((N, 6) pos + rotvec, each
  frame holding its demo's first / last TCP pose; UMI shares them across every episode cut from
  one demo, exUMI takes them from the unfiltered pose). Import keeps them; export copies them
  from the source when it has them and computes them from each episode's first / last
  end-effector pose only when it does not (``demo_poses`` in the export's attrs says which).
- UMI's and exUMI's readers bring their own JPEG-XL codec class, registered under imagecodecs'
  id, whose ``__init__`` takes exactly :data:`UMI_JPEGXL_KEYS`; zarr builds it from the config in
  each ``.zarray``, so export writes that config with those keys only (newer imagecodecs add
  ``bitspersample`` and ``squeeze``, which that class refuses). Checked against UMI d095ba9
  (zarr 2.16, numcodecs 0.11, imagecodecs 2023.9.18) and exUMI main 3fba41c / tpp
  (imagecodecs 2024.12.30), whose codec classes are the same.

Both directions stream one episode at a time (memory bounded by the largest episode).
"""

from __future__ import annotations

import os
from pathlib import Path

import numpy as np
import zarr
from imagecodecs.numcodecs import Jpegxl
from tqdm.auto import tqdm

from exumi_jax.data.replace import staged_output
from exumi_jax.data.schema import EPISODE_KEYS, IMAGE_KEYS
from exumi_jax.data.store import WRITER, create_dataset, open_dataset

__all__ = [
    "detect_tactile_order",
    "import_dataset",
    "export_umi",
    "ORDERS",
    "ConvertError",
    "UMI_REQUIRED_KEYS",
    "UMI_JPEGXL_KEYS",
    "UmiJpegXl",
    "check_umi_exportable",
]

ORDERS = {
    "exumi": ["grey", "brighter", "darker"],
    "reference": ["darker", "brighter", "grey"],
}


# what UMI's dataset reads (besides meta/episode_ends and the demo poses, which export computes
# when the source lacks them): its task config's observations and SequenceSampler's actions
UMI_REQUIRED_KEYS = (
    "camera0_rgb",
    "robot0_eef_pos",
    "robot0_eef_rot_axis_angle",
    "robot0_gripper_width",
)
DEMO_POSE_KEYS = ("robot0_demo_start_pose", "robot0_demo_end_pose")
# the __init__ arguments of UMI's JpegXl (diffusion_policy/codecs/imagecodecs_numcodecs.py)
UMI_JPEGXL_KEYS = (
    "level",
    "effort",
    "distance",
    "lossless",
    "decodingspeed",
    "photometric",
    "planar",
    "usecontainer",
    "index",
    "keeporientation",
    "numthreads",
)


class ConvertError(ValueError):
    pass


class UmiJpegXl(Jpegxl):
    """imagecodecs' JPEG-XL codec whose stored config holds exactly the keys UMI's codec class
    takes (:data:`UMI_JPEGXL_KEYS`), with every value written out, so the export opens with
    whatever imagecodecs version the reader has."""

    def get_config(self) -> dict:
        return {"id": self.codec_id, **{k: getattr(self, k, None) for k in UMI_JPEGXL_KEYS}}


def detect_tactile_order(ds, sample_frames: int = 64) -> str:
    """``"exumi"`` or ``"reference"`` for ``data/tactile_combined`` of an open dataset."""
    attrs = ds.attrs
    tac = attrs.get("tactile")
    rep = tac.get("representation") if isinstance(tac, dict) else None
    order = attrs.get("tactile_channel_order") or rep
    for name, chans in ORDERS.items():
        if order == chans:
            return name
    n = ds.num_frames
    idx = np.unique(np.linspace(0, n - 1, min(n, sample_frames)).astype(int))
    arr = ds.array("tactile_combined")
    means = np.mean([arr[int(i)].reshape(-1, 3).mean(0) for i in idx], axis=0)
    k = int(np.argmax(means))
    if k == 1 or means[k] < 2 * np.partition(means, 1)[1]:
        raise ConvertError(
            f"{ds.path}: cannot tell the tactile channel order from the data (channel means "
            f"{np.round(means, 1).tolist()}); pass tactile_order=exumi|reference"
        )
    return "exumi" if k == 0 else "reference"


def import_dataset(
    src: str | os.PathLike,
    out: str | os.PathLike,
    tactile_order: str = "auto",
    fps: float = 59.94,
    overwrite: bool = False,
    progress: bool = True,
) -> dict:
    """Copy ``src`` (UMI / exUMI zarr or .zarr.zip) into our store at ``out``; returns a summary."""
    ds = open_dataset(src)
    if ds.num_episodes == 0:
        raise ConvertError(f"{src}: no episodes")
    keys = ds.keys
    has_tactile = "tactile_combined" in keys
    order = None
    if has_tactile:
        order = detect_tactile_order(ds) if tactile_order == "auto" else tactile_order
        if order not in ORDERS:
            raise ConvertError(f"tactile_order must be auto|exumi|reference, got {tactile_order!r}")
    required = [k for k in EPISODE_KEYS if k in keys or k == "timestamp"]
    missing = [k for k in EPISODE_KEYS if k not in required]
    conversions = []
    if order == "reference":
        conversions.append(
            "tactile_combined channels reversed: [darker, brighter, grey] -> [grey, brighter, darker]"
        )
    if "timestamp" not in keys:
        conversions.append(f"timestamp synthesised as frame_index / {fps} per episode")
    attrs = {
        "source": "import",
        "imported_from": str(src),
        "source_attrs": ds.attrs,
        "conversions": conversions,
        "required_keys": required,
        "missing_keys": missing,
        "fps": ds.attrs.get("fps", fps),
    }
    if has_tactile:
        attrs["tactile"] = {**(ds.attrs.get("tactile") or {}), "representation": ORDERS["exumi"]}
        attrs["tactile_source_channel_order"] = ORDERS[order]
    with staged_output(out, overwrite=overwrite, sources=[src]) as tmp:
        return _copy_episodes(
            ds, create_dataset(tmp, attrs=attrs), order, fps, progress, conversions, missing
        )


def _copy_episodes(ds, store, order, fps, progress, conversions, missing) -> dict:
    for i in tqdm(range(ds.num_episodes), desc="import", unit="episode", disable=not progress):
        ep = ds.episode(i)
        if order == "reference":
            ep["tactile_combined"] = np.ascontiguousarray(ep["tactile_combined"][..., ::-1])
        if "timestamp" not in ep:
            n = len(next(iter(ep.values())))
            ep["timestamp"] = np.arange(n, dtype=np.float64) / fps
        for k, spec in EPISODE_KEYS.items():  # UMI writes some float keys as float64
            if k in ep and ep[k].dtype != spec.dtype and np.issubdtype(spec.dtype, np.floating):
                ep[k] = ep[k].astype(spec.dtype)
        store.append_episode(ep)
    summary = {
        "episodes": store.num_episodes,
        "frames": store.num_frames,
        "tactile_order": order,
        "conversions": conversions,
        "missing_keys": missing,
    }
    store.close()
    return summary


def _demo_poses(ep: dict[str, np.ndarray]) -> dict[str, np.ndarray]:
    """The demo start / end poses UMI reads, for the keys the episode lacks: each frame holds
    the episode's first / last end-effector pose (pos + rotvec, float64)."""
    pose = np.concatenate([ep["robot0_eef_pos"], ep["robot0_eef_rot_axis_angle"]], 1).astype(
        np.float64
    )
    made = {
        "robot0_demo_start_pose": np.broadcast_to(pose[0], pose.shape).copy(),
        "robot0_demo_end_pose": np.broadcast_to(pose[-1], pose.shape).copy(),
    }
    return {k: v for k, v in made.items() if k not in ep}


def check_umi_exportable(ds) -> None:
    """ConvertError (one line, naming the missing keys) unless ``ds`` can be a UMI dataset."""
    missing = [k for k in UMI_REQUIRED_KEYS if k not in ds.keys]
    if missing:
        raise ConvertError(
            f"{ds.path}: cannot be exported as a UMI dataset: it has no {', '.join(missing)} "
            f"(UMI's dataset reads {', '.join(UMI_REQUIRED_KEYS)})"
        )
    if ds.num_episodes == 0:
        raise ConvertError(f"{ds.path}: no episodes to export")


def export_umi(
    src: str | os.PathLike,
    out: str | os.PathLike,
    compression_level: int = 99,
    lossless: bool = False,
    overwrite: bool = False,
    progress: bool = True,
) -> dict:
    """Write our dataset ``src`` in UMI's layout at ``out`` (``.zarr.zip`` -> ZipStore).

    Images are JPEG-XL (UMI's ``JpegXl(level=99)`` by default, which re-encodes them lossily;
    ``lossless=True`` for an exact copy), one frame per chunk, with a codec config UMI's reader
    accepts (:class:`UmiJpegXl`); low-dim arrays are copied bit-exactly; tactile channels in
    the reference order; demo start/end poses from the source, else computed. A source that
    cannot be a UMI dataset is refused before anything is written (:class:`ConvertError`), and
    the export is written under a temporary name and renamed at the end. Arrays are allocated
    at their final size first, so a ZipStore writes each chunk once.
    """
    ds = open_dataset(src)
    check_umi_exportable(ds)
    out = Path(out)
    with staged_output(out, overwrite=overwrite, sources=[src]) as tmp:
        return _write_umi(ds, src, out, tmp, compression_level, lossless, progress)


def _write_umi(ds, src, out: Path, tmp: Path, compression_level, lossless, progress) -> dict:
    zstore = (
        zarr.storage.ZipStore(str(tmp), mode="w")
        if out.name.endswith(".zip")
        else zarr.storage.DirectoryStore(str(tmp))
    )
    try:
        return _fill_umi(ds, src, out, zstore, compression_level, lossless, progress)
    finally:
        if hasattr(zstore, "close"):
            zstore.close()


def _fill_umi(ds, src, out: Path, zstore, compression_level, lossless, progress) -> dict:
    root = zarr.group(store=zstore, overwrite=True)
    data, meta = root.create_group("data"), root.create_group("meta")
    n = ds.num_frames
    codec = UmiJpegXl(level=100 if lossless else compression_level, lossless=lossless, numthreads=1)
    spec = dict(ds.frame_spec())
    from_source = [k for k in DEMO_POSE_KEYS if k in spec]
    for k in DEMO_POSE_KEYS:
        spec.setdefault(k, ((6,), np.dtype(np.float64)))
    arrays = {}
    for key, (shape, dtype) in spec.items():
        img = key in IMAGE_KEYS
        arrays[key] = data.zeros(
            key, shape=(n,) + tuple(shape), dtype=dtype,
            chunks=(1,) + tuple(shape) if img else (max(1, n),) + tuple(shape),
            compressor=codec if img else None,
        )  # fmt: skip
    lowdim: dict[str, list[np.ndarray]] = {k: [] for k in spec if k not in IMAGE_KEYS}
    for i in tqdm(range(ds.num_episodes), desc="export umi", unit="episode", disable=not progress):
        s, e = ds.episode_bounds(i)
        ep = ds.episode(i)
        ep.update(_demo_poses(ep))
        if "tactile_combined" in ep:
            ep["tactile_combined"] = np.ascontiguousarray(ep["tactile_combined"][..., ::-1])
        for key in spec:
            if key in IMAGE_KEYS:
                arrays[key][s:e] = ep[key]
            else:
                lowdim[key].append(ep[key])
    for key, parts in lowdim.items():  # one write per low-dim array (one chunk each)
        arrays[key][:] = np.concatenate(parts)
    meta.array("episode_ends", ds.episode_ends.astype(np.int64), compressor=None)
    demo_poses = {
        k: "source" if k in from_source else "computed: the episode's first / last eef pose"
        for k in DEMO_POSE_KEYS
    }
    root.attrs.update({
        "exported_from": str(src),
        "tactile_channel_order": ORDERS["reference"],
        "fps": ds.attrs.get("fps"),
        "demo_poses": demo_poses,
        "written_by": WRITER,  # lets a later overwrite=true replace this export
    })  # fmt: skip
    return {
        "episodes": ds.num_episodes,
        "frames": n,
        "keys": sorted(spec),
        "path": str(out),
        "demo_poses": demo_poses,
    }
