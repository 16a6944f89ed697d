# URAvatar: universal relightable Gaussian codec avatars, as a staged, cached pipeline.
# The table of contents: config, helpers, one include per stage group, and the final target.

from snakemake.utils import min_version

min_version("9.0")


configfile: "config/config.yaml"


report: "workflow/report/workflow.rst"


include: "workflow/rules/common.smk"
include: "workflow/rules/synthetic.smk"
include: "workflow/rules/imports.smk"
include: "workflow/rules/resources.smk"
include: "workflow/rules/ingest.smk"
include: "workflow/rules/landmarks.smk"
include: "workflow/rules/colmap.smk"
include: "workflow/rules/head_pose.smk"
include: "workflow/rules/mesh_track.smk"
include: "workflow/rules/albedo.smk"
include: "workflow/rules/uv_unwrap.smk"
include: "workflow/rules/light_init.smk"
include: "workflow/rules/studio.smk"
include: "workflow/rules/prior.smk"
include: "workflow/rules/personalize.smk"
include: "workflow/rules/export.smk"
include: "workflow/rules/evaluate.smk"


onerror:
    print(failure_summary(run_failures(log, Path("logs"), RUN_STARTED)), file=sys.stderr)


rule all:
    input:
        get_final_output(),
    localrule: True
    default_target: True
