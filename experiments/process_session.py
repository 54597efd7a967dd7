"""Raw session -> dataset, with the data-usability report.

    python -m experiments.process_session session=DIR out=dataset.zarr [latency_s=0.087]
        [video_starts=starts.json] [resolution=224] [rgb_resolution=224] [min_frames=30] ...

Every key of :class:`exumi_jax.data.raw.session.ProcessConfig` can be set. Appends to ``out`` if
it exists (re-running is idempotent). Writes ``DIR/processed/report.json`` (and
``latency.json`` + plot when the latency is fitted here) and prints the report table.
Each video starts at its GoPro timecode (to the frame), else its MP4 creation time (1 s);
``video_starts=starts.json`` (``{"demo_000.mp4": 1765000011.237, ...}``) wins over both.
The report and the dataset's attrs record which (``video_start_sources``).
Exits 1 with a one-line error naming the file at fault when the session is unusable.
"""

from __future__ import annotations

from dataclasses import dataclass

from exumi_jax.cli import hydra_entry_point
from exumi_jax.data.raw.session import ProcessConfig, format_report, process_session


@dataclass
class ProcessSessionConfig(ProcessConfig):
    session: str = "???"
    out: str = "???"


def run(cfg: ProcessSessionConfig) -> dict:
    proc = ProcessConfig(**{k: getattr(cfg, k) for k in ProcessConfig.__dataclass_fields__})
    report = process_session(cfg.session, cfg.out, proc)
    print(format_report(report))
    print(f"dataset: {cfg.out}; report: {cfg.session}/processed/report.json")
    return report


main = hydra_entry_point("process_session", ProcessSessionConfig, run)

if __name__ == "__main__":
    main()
