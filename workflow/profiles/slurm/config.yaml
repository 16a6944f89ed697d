# SLURM cluster runs through snakemake-executor-plugin-slurm (written against 2.8.0):
#
#   pip install --no-deps snakemake-executor-plugin-slurm==2.8.0 snakemake-executor-plugin-slurm-jobstep==0.6.1
#   snakemake --profile workflow/profiles/slurm            # add -n first to see the plan
#
# --no-deps: plugin 2.8.0 declares numpy>=2.4.5, while the pinned OpenCV needs numpy<2.3; the
# plugin runs on the pinned numpy (only its optional efficiency report uses numpy).
# On a cluster without accounting storage (no sacct) add `slurm-status-command: squeue` and
# make sure the cluster's MinJobAge is several minutes, so finished jobs stay visible to squeue.
# tests/test_slurm_cluster.py runs the demo subject's first stages with this profile on a
# one-node test cluster (its partition and memory swapped in, GPU keys dropped).
#
# Use it alone: adding `--workflow-profile workflow/profiles/default` would bring that
# profile's `cores: all` along (a workflow profile overrides this one key by key), capping
# the cores of all running SLURM jobs together at the submitting machine's count. A dry run
# prints `--threads 1` (Snakemake dry runs default to one core); pass `--cores 64` to see
# the threads and cpus_per_task a real submission gets.
#
# The partition names below ("cpu") are placeholders: set your site's partition (and, where
# the cluster asks for one, add `slurm_account: "'<account>'"`) under default-resources.
# String resources are written with inner quotes ("'cpu'") so Snakemake keeps them as strings
# instead of evaluating them as Python names. Every resource string is a Python expression
# Snakemake evaluates per job with `attempt` (1 on the first try, 2 and 3 on the retries),
# `threads`, `input` and `wildcards` in scope, so a job killed for memory or time is
# resubmitted with more of both.
#
# Threads per job come from the workflow config (`threads:` in config/config.yaml, 2 by
# default; outputs are reproducible for a fixed thread count), and `cpus_per_task` follows
# them. For more cores per job raise `threads` in the config (or pass `--config threads=8`)
# rather than `--set-threads`, so the thread count that outputs depend on stays in the config.
#
# Sizes are starting points: at the `tiny` scale every job peaks under 1.5 GB of RSS
# (max_rss in results/benchmarks/<rule>/*.tsv of a local run; uv_unwrap and albedo the
# most). Runtimes are sized for the `small` preset, extrapolated from `tiny` wall times by
# pixels x frames (neither `small` nor `paper` was measured): synth_phone took 17 min at
# `tiny` on 2 threads, and `paper` has about 480 times its pixels x frames, so paper-scale
# runs need more threads and far longer runtimes than these. Check the benchmark TSVs of a
# first cluster run and adjust.

executor: slurm
jobs: 100                 # SLURM jobs in flight at once
retries: 2                # resubmit a failed job twice, with `attempt` scaling its resources
latency-wait: 60          # shared file systems may show a job's outputs late
rerun-incomplete: true
keep-going: true          # one failing subject does not stop the others
printshellcmds: true
show-failed-logs: true

slurm-logdir: logs/slurm  # sbatch logs beside the rules' own logs/<rule>/

default-resources:
  slurm_partition: "'cpu'"
  runtime: "60 * attempt"       # minutes
  mem_mb: "4000 * attempt"
  cpus_per_task: "threads"

set-resources:
  # Light rules.
  synth_environment:
    runtime: "30 * attempt"
    mem_mb: "2000 * attempt"
  import_goliath_phone:
    runtime: "60 * attempt"
    mem_mb: "8000 * attempt"
  ingest:
    runtime: "60 * attempt"
    mem_mb: "8000 * attempt"
  landmarks:
    runtime: "60 * attempt"
    mem_mb: "8000 * attempt"
  head_pose:
    runtime: "60 * attempt"
    mem_mb: "4000 * attempt"
  # Heavy rules: the ground-truth renderer (synth_phone, synth_studio), structure from
  # motion (colmap) and inverse-rendering mesh tracking (mesh_track).
  synth_phone:
    runtime: "480 * attempt"
    mem_mb: "16000 * attempt"
  synth_studio:
    runtime: "480 * attempt"
    mem_mb: "16000 * attempt"
  colmap:
    runtime: "240 * attempt"
    mem_mb: "16000 * attempt"
  mesh_track:
    runtime: "480 * attempt"
    mem_mb: "16000 * attempt"
  # Appearance rules (single-threaded torch; at `tiny` uv_unwrap peaks at 1.5 GB, albedo 1.2 GB).
  uv_atlas:
    runtime: "60 * attempt"
    mem_mb: "4000 * attempt"
  uv_unwrap:
    runtime: "120 * attempt"
    mem_mb: "8000 * attempt"
  albedo:
    runtime: "240 * attempt"
    mem_mb: "16000 * attempt"
  light_init:
    runtime: "120 * attempt"
    mem_mb: "8000 * attempt"
  # Studio corpus, per subject (like mesh_track: the tracker over every camera of every frame).
  import_goliath_studio:
    runtime: "240 * attempt"
    mem_mb: "16000 * attempt"
  studio_track:
    runtime: "480 * attempt"
    mem_mb: "16000 * attempt"
  studio_uv:
    runtime: "240 * attempt"
    mem_mb: "16000 * attempt"
  # GPU rules: the prior's training (one job over the corpus) and its evaluation. The
  # plugin reads cpus_per_task before cpus_per_gpu; set prior_train.processes in the config to
  # the GPU count so torchrun starts one worker per GPU.
  prior_train:
    slurm_partition: "'gpu'"
    gpu: 1
    gpu_model: "'a100'"
    cpus_per_task: 8
    runtime: "2880 * attempt"
    mem_mb: "64000 * attempt"
  prior_evaluate:
    slurm_partition: "'gpu'"
    gpu: 1
    gpu_model: "'a100'"
    runtime: "240 * attempt"
    mem_mb: "32000 * attempt"
  light_fit:
    slurm_partition: "'gpu'"
    gpu: 1
    gpu_model: "'a100'"
    runtime: "240 * attempt"
    mem_mb: "32000 * attempt"
  finetune:
    slurm_partition: "'gpu'"
    gpu: 1
    gpu_model: "'a100'"
    runtime: "720 * attempt"
    mem_mb: "32000 * attempt"
  export:
    runtime: "120 * attempt"
    mem_mb: "16000 * attempt"
  baseline_fit:
    runtime: "240 * attempt"
    mem_mb: "16000 * attempt"
  evaluate:
    runtime: "120 * attempt"
    mem_mb: "16000 * attempt"
  # (tests/test_profiles.py checks that every rule named here exists in the workflow).
