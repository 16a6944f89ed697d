# Everything that is not a rule: validation, sheets, wildcard constraints, input functions.

import shlex
import sys
import time
from pathlib import Path

sys.path.insert(0, workflow.basedir)

from uravatar.config import ScalePreset, prior_map_size
from uravatar.failures import failure_summary, run_failures
from uravatar.render.environments import PROCEDURAL_ENVIRONMENTS
from uravatar.workflow_environment import export_checkout
from uravatar.workflow_validation import ConfigurationError, read_sheet, validate_config

export_checkout(workflow.basedir)  # steps import this checkout (uravatar.workflow_environment)
SCHEMAS = Path(workflow.basedir) / "workflow" / "schemas"
RUN_STARTED = time.time() - 1.0  # logs written from here on belong to this run (the failure summary)
ENV = "../../envs/uravatar.yaml"  # relative to the rule files

try:
    validate_config(config, SCHEMAS / "config.schema.yaml", source="config")
    SUBJECTS = read_sheet(config["subjects"], SCHEMAS / "subjects.schema.yaml")
    STUDIO = read_sheet(config["studio"], SCHEMAS / "studio.schema.yaml")
except ConfigurationError as error:
    raise WorkflowError(f"invalid configuration: {error}") from None

PRESET = ScalePreset.from_config(config)
PRESET_JSON = PRESET.to_json()
TEMPLATE_ARGS = (
    f"--template-columns {PRESET.template_columns} --template-rows {PRESET.template_rows} "
    f"--eye-segments {PRESET.eye_segments}"
)
GAUSSIAN_MAP_SIZE = config.get("prior_train", {}).get("gaussian_map_size")  # None: the model preset's
PRIOR_MAP_SIZE = prior_map_size(config["scale"], GAUSSIAN_MAP_SIZE)  # the prior's input maps (uravatar.config)
GAUSSIAN_MAP_ARGS = "" if GAUSSIAN_MAP_SIZE is None else f"--gaussian-map-size {GAUSSIAN_MAP_SIZE}"


def step_command(name):
    """The command that runs step module `name` (``export_checkout`` above puts this checkout on PYTHONPATH)."""
    return f"python -m uravatar.steps.{name}"



wildcard_constraints:
    subject="[A-Za-z0-9_-]+",
    env="|".join(PROCEDURAL_ENVIRONMENTS),
    columns="[0-9]+",
    rows="[0-9]+",
    eyes="[0-9]+",
    size="[0-9]+",


def _environment_file(spec):
    """A procedural environment name maps to its generated EXR; anything else is a path."""
    if spec in PROCEDURAL_ENVIRONMENTS:
        return f"results/synthetic/environments/{spec}.exr"
    return spec


def _environment_name(spec):
    return spec if spec in PROCEDURAL_ENVIRONMENTS else Path(spec).stem


def _heldout_specs(subject):
    text = SUBJECTS.loc[subject, "heldout_environments"]
    return [s for s in text.split(",") if s]


def get_phone_environment(wildcards):
    return _environment_file(SUBJECTS.loc[wildcards.subject, "environment"])


def get_heldout_environments(wildcards):
    return [_environment_file(s) for s in _heldout_specs(wildcards.subject)]


def get_phone_environment_arg(wildcards):
    spec = SUBJECTS.loc[wildcards.subject, "environment"]
    return shlex.quote(f"{_environment_name(spec)}={_environment_file(spec)}")


def get_heldout_args(wildcards):
    return " ".join(
        f"--heldout {shlex.quote(f'{_environment_name(s)}={_environment_file(s)}')}"
        for s in _heldout_specs(wildcards.subject)
    )


def get_uv_atlas(wildcards):
    """The template's UV atlas at the preset's sizes (a resource shared by every subject)."""
    return (
        f"results/resources/uv_atlas_{PRESET.template_columns}x{PRESET.template_rows}"
        f"x{PRESET.eye_segments}_{PRESET.texture_size}.npz"
    )


def get_reference_environment(wildcards):
    """The environment a synthetic subject was rendered with (an input of the synthetic world the
    operator knows, not its ground truth), for light_init's comparison preview; none for real scans."""
    if SUBJECTS.loc[wildcards.subject, "source"] == "synthetic":
        return get_phone_environment(wildcards)
    return []


def get_reference_environment_arg(wildcards, input):
    if not input.reference_environment:
        return ""
    return f"--reference-environment {shlex.quote(str(input.reference_environment))}"


def get_vgg_weights_arg(wildcards):
    """finetune's L_perc: a local VGG-16 state dict when configured (never downloaded)."""
    path = config["finetune"].get("vgg_weights") or ""
    return f"--vgg-weights {shlex.quote(path)}" if path else ""


def get_finetune_freeze_arg(wildcards):
    parts = config["finetune"].get("freeze") or []
    return ("--freeze " + " ".join(parts)) if parts else ""


def get_finetune_part_rates_arg(wildcards):
    scales = config["finetune"].get("part_lr_scales") or {}
    return ("--part-lr-scale " + " ".join(f"{k}={v}" for k, v in sorted(scales.items()))) if scales else ""


def get_synthetic_seed(sheet):
    return lambda wildcards: int(sheet.loc[wildcards.subject, "seed"])


def get_ingest_source(wildcards):
    """What ingest reads: the synthetic bundle, an imported Goliath bundle, or the sheet's path."""
    row = SUBJECTS.loc[wildcards.subject]
    if row["source"] == "synthetic":
        return f"results/synthetic/phone/{wildcards.subject}/capture"
    if row["source"] == "goliath_phone":
        return f"results/imports/{wildcards.subject}/capture"
    return row["path"]


def get_ingest_source_kind(wildcards):
    source = SUBJECTS.loc[wildcards.subject, "source"]
    return "bundle" if source in ("synthetic", "goliath_phone") else source


def get_ingest_source_path(wildcards):
    return get_ingest_source(wildcards)


def get_goliath_heads(wildcards):
    return SUBJECTS.loc[wildcards.subject, "path"]


def synthetic_phone_subjects():
    return SUBJECTS.index[SUBJECTS["source"] == "synthetic"].tolist()


def evaluated_subjects(split=None):
    """Synthetic phone subjects with held-out captures (Table 1's evaluation), of one split."""
    return [
        s
        for s in synthetic_phone_subjects()
        if _heldout_specs(s) and (split is None or SUBJECTS.loc[s, "split"] == split)
    ]


def real_phone_subjects():
    """Phone subjects with no ground truth (videos, stills, imports): self-reenactment evaluates them."""
    return SUBJECTS.index[SUBJECTS["source"] != "synthetic"].tolist()


def hold_out_reenactment(wildcards):
    """The flag that leaves a real subject's self-reenactment frames out of light fit, finetune and
    the baseline (uravatar.evaluation.reenactment); synthetic subjects are evaluated on held-out
    relighting captures instead and train on every frame."""
    return "" if SUBJECTS.loc[wildcards.subject, "source"] == "synthetic" else "--hold-out-reenactment"


def synthetic_studio_subjects():
    return STUDIO.index[STUDIO["source"] == "synthetic"].tolist()


# Plain dicts of the studio sheet: input functions run once per job, and a pandas .loc lookup
# costs ~0.2 ms, which a 342-subject corpus plan pays thousands of times.
STUDIO_SOURCE = STUDIO["source"].to_dict()
STUDIO_SPLIT = STUDIO["split"].to_dict()


def _studio_capture(subject):
    """(the rule output that holds a subject's studio capture bundle, the bundle folder)."""
    if STUDIO_SOURCE[subject] == "synthetic":
        folder = f"results/synthetic/studio/{subject}/capture"
        return folder, folder
    return f"results/imports/{subject}/studio", f"results/imports/{subject}/studio/capture"


def get_studio_capture(wildcards):
    """The studio bundle's producing output: generated (synth_studio) or imported (Goliath)."""
    return _studio_capture(wildcards.subject)[0]


def get_studio_capture_dir(wildcards):
    return _studio_capture(wildcards.subject)[1]


def get_goliath_studio_path(wildcards):
    return STUDIO.loc[wildcards.subject, "path"]


def studio_subjects(split):
    return [subject for subject, value in STUDIO_SPLIT.items() if value == split]


def _studio_paths(subject):
    """(capture bundle folder, s01_track, s02_uv) of a studio subject."""
    return _studio_capture(subject)[1], f"results/studio/{subject}/s01_track", f"results/studio/{subject}/s02_uv"


def get_prior_inputs(split):
    """Named inputs (capture, s01_track, s02_uv of every subject of a split) for unpack()."""

    def inputs(wildcards):
        named = {}
        for subject in studio_subjects(split):
            named[f"{subject}_capture"] = _studio_capture(subject)[0]
            _, named[f"{subject}_track"], named[f"{subject}_uv"] = _studio_paths(subject)
        return named

    return inputs


def get_prior_subject_args(split):
    return lambda wildcards: " ".join(
        "--subject " + " ".join(shlex.quote(x) for x in (subject, *_studio_paths(subject)))
        for subject in studio_subjects(split)
    )


def get_export_driver_uv(wildcards):
    """s02_uv of the first held-out studio subject (else the first studio subject): its ΔG maps
    drive the export's expression-transfer demo with another identity's expressions."""
    drivers = studio_subjects("heldout") or list(STUDIO_SPLIT)
    return f"results/studio/{drivers[0]}/s02_uv"


def gpu_lease(command, gpus):
    """A command that takes one GPU takes the machine's first free one (uravatar.gpu_lease), so
    several GPU jobs on one multi-GPU machine each get their own CUDA_VISIBLE_DEVICES."""
    if int(gpus) != 1:
        return command
    return command.replace("python -m", "python -m uravatar.gpu_lease -- python -m", 1)


def data_parallel_launcher(step, processes, gpus=0):
    """One process (on a GPU of its own when gpus is 1), or torchrun with `processes`
    data-parallel workers (gloo on CPU; on a GPU machine one worker per visible GPU)."""
    if int(processes) <= 1:
        return gpu_lease(step_command(step), gpus)
    return step_command(step).replace(
        "python -m", f"OMP_NUM_THREADS=1 python -m torch.distributed.run --standalone --nproc_per_node {int(processes)} -m", 1
    )


def get_prior_launcher(wildcards, threads):
    """prior_train's launcher: prior_train.processes workers, prior_train.gpus GPUs."""
    return data_parallel_launcher("prior_train", config["prior_train"]["processes"], config["prior_train"]["gpus"])


def get_finetune_launcher(wildcards, threads):
    """finetune's launcher: finetune.processes workers (the step gives the same numbers either way)."""
    return data_parallel_launcher("finetune", config["finetune"]["processes"])


def get_final_output():
    targets = expand("results/synthetic/phone/{subject}/manifest.json", subject=synthetic_phone_subjects())
    targets.extend(
        expand("results/subjects/{subject}/{stage}", subject=SUBJECTS.index, stage=["06_uv", "07_light_init", "08_light_fit", "09_finetune", "10_export"])
    )
    # Table 1 needs held-out relighting captures with ground truth: synthetic subjects with some.
    targets.extend(f"results/subjects/{subject}/12_eval" for subject in evaluated_subjects())
    # ... and pooled over the subjects of each split (validation: settings are chosen on it).
    targets.extend(f"results/evaluation/{split}" for split in sorted({SUBJECTS.loc[s, "split"] for s in evaluated_subjects()}))
    # Real captures have no ground truth: self-reenactment on frames held out of the avatar.
    targets.extend(f"results/subjects/{subject}/12_eval_real" for subject in real_phone_subjects())
    # The studio corpus is reached through the prior's evaluation (which needs every subject's
    # chain); listing 342 synth manifests as targets too made the corpus dry run 10 % slower.
    targets.append("results/prior/evaluation")
    return targets
