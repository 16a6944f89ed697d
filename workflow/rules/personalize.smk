# Personalization of the universal prior to a phone scan (URAvatar Sec. 3.3): 08_light_fit (the
# scan's environment as 512 distant lights through the frozen prior), then 09_finetune (every
# encoder and decoder trained on the scan under the frozen fitted lights). Contracts:
# docs/personalize.md.


rule light_fit:
    input:
        prior="results/prior/train",
        ingest="results/subjects/{subject}/00_ingest",
        landmarks="results/subjects/{subject}/01_landmarks",
        head_pose="results/subjects/{subject}/03_head_pose",
        mesh_track="results/subjects/{subject}/04_mesh_track",
        uv="results/subjects/{subject}/06_uv",
        light_init="results/subjects/{subject}/07_light_init",
        reference_environment=get_reference_environment,
    output:
        light_fit=report(
            directory("results/subjects/{subject}/08_light_fit"),
            patterns=["{figure,comparison|renders|loss}.png"],
            caption="../report/light_fit.rst",
            category="Personalization",
            subcategory="{subject}",
        ),
    params:
        step=step_command("light_fit"),
        iterations=lookup(dpath="light_fit/iterations", within=config),
        frames=lookup(dpath="light_fit/frames", within=config),
        smoothness=lookup(dpath="light_fit/smoothness", within=config),
        hold_out=hold_out_reenactment,
        reference=get_reference_environment_arg,
    log:
        "logs/light_fit/{subject}.log",
    benchmark:
        "results/benchmarks/light_fit/{subject}.tsv"
    conda:
        ENV
    threads: lookup(dpath="threads", within=config)
    shell:
        "{params.step} --subject {wildcards.subject} --prior {input.prior} --ingest {input.ingest} "
        "--landmarks {input.landmarks} --head-pose {input.head_pose} --mesh-track {input.mesh_track} "
        "--uv {input.uv} --light-init {input.light_init} --iterations {params.iterations} "
        "--frames {params.frames} --smoothness {params.smoothness} {params.hold_out} {params.reference} --out {output.light_fit} --threads {threads} 2> {log}"


rule finetune:
    input:
        prior="results/prior/train",
        ingest="results/subjects/{subject}/00_ingest",
        landmarks="results/subjects/{subject}/01_landmarks",
        head_pose="results/subjects/{subject}/03_head_pose",
        mesh_track="results/subjects/{subject}/04_mesh_track",
        uv="results/subjects/{subject}/06_uv",
        light_init="results/subjects/{subject}/07_light_init",
        light_fit="results/subjects/{subject}/08_light_fit",
    output:
        finetune=report(
            directory("results/subjects/{subject}/09_finetune"),
            patterns=["{figure,preview|loss}.png"],
            caption="../report/finetune.rst",
            category="Personalization",
            subcategory="{subject}",
        ),
    params:
        launcher=get_finetune_launcher,
        steps=lookup(dpath="finetune/steps", within=config),
        batch_size=lookup(dpath="finetune/batch_size", within=config),
        lr=lookup(dpath="finetune/lr", within=config),
        checkpoint_every=lookup(dpath="finetune/checkpoint_every", within=config),
        frames=lookup(dpath="finetune/frames", within=config),
        hold_out=hold_out_reenactment,
        image_scale=lookup(dpath="finetune/image_scale", within=config),
        ssim_weight=lookup(dpath="finetune/ssim_weight", within=config),
        freeze=get_finetune_freeze_arg,
        vgg=get_vgg_weights_arg,
        texture_lr_scale=lookup(dpath="finetune/texture_lr_scale", within=config),
        part_rates=get_finetune_part_rates_arg,
        geometry_weight=lookup(dpath="finetune/geometry_weight", within=config),
        face_weight=lookup(dpath="finetune/face_weight", within=config),
        texture_smoothness=lookup(dpath="finetune/texture_smoothness", within=config),
        light_response_tie=lookup(dpath="finetune/light_response_tie", within=config),
        guide_geometry=lookup(dpath="finetune/guide_geometry", within=config),
        # Checkpoints outside the output: a killed finetune resumes (as prior_train's).
        work="results/cache/finetune/{subject}",
    log:
        "logs/finetune/{subject}.log",
    benchmark:
        "results/benchmarks/finetune/{subject}.tsv"
    conda:
        ENV
    threads: max(config["threads"], config["finetune"]["processes"])  # a core per data-parallel worker
    shell:
        "{params.launcher} --subject {wildcards.subject} --prior {input.prior} --ingest {input.ingest} "
        "--landmarks {input.landmarks} --head-pose {input.head_pose} --mesh-track {input.mesh_track} "
        "--uv {input.uv} --light-init {input.light_init} --light-fit {input.light_fit} --steps {params.steps} --batch-size {params.batch_size} "
        "--lr {params.lr} --checkpoint-every {params.checkpoint_every} --frames {params.frames} {params.hold_out} "
        "--image-scale {params.image_scale} --ssim-weight {params.ssim_weight} {params.freeze} {params.vgg} --texture-lr-scale {params.texture_lr_scale} {params.part_rates} --geometry-weight {params.geometry_weight} --face-weight {params.face_weight} --texture-smoothness {params.texture_smoothness} --light-response-tie {params.light_response_tie} --guide-geometry {params.guide_geometry} --work {params.work} --out {output.finetune} "
        "--threads {threads} 2> {log}"
