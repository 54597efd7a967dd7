# @package _global_
# What every entry point shares (each primary config lists it in its defaults as
# common/entry_point): Hydra runs in the current directory, writes no .hydra/ output folder and
# logs to stdout.
defaults:
  - override /hydra/job_logging: stdout

hydra:
  run:
    dir: .
  output_subdir: null
  job:
    chdir: false
