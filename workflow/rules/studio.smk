# The studio corpus, reprocessed per subject with the phone scans' code (URAvatar Sec. 3.2.6:
# the same tracking, albedo and UV steps): s01_track (head pose from triangulated landmarks, the
# mesh tracker over every camera), s02_uv (albedo of the fully lit frames, T_mean / G_mean / ΔG in
# the prior's UV layout, the training-sample table). Contracts: docs/studio_capture.md.


rule studio_track:
    input:
        capture=get_studio_capture,
    output:
        track=directory("results/studio/{subject}/s01_track"),
    params:
        step=step_command("studio_track"),
        capture=get_studio_capture_dir,
        template=TEMPLATE_ARGS,
        iterations_scale=lookup(dpath="studio_track/iterations_scale", within=config),
    log:
        "logs/studio_track/{subject}.log",
    benchmark:
        "results/benchmarks/studio_track/{subject}.tsv"
    conda:
        ENV
    threads: lookup(dpath="threads", within=config)
    shell:
        "{params.step} --subject {wildcards.subject} --capture {params.capture} {params.template} "
        "--iterations-scale {params.iterations_scale} --out {output.track} --threads {threads} 2> {log}"


rule studio_uv:
    input:
        capture=get_studio_capture,
        track="results/studio/{subject}/s01_track",
    output:
        uv=directory("results/studio/{subject}/s02_uv"),
    params:
        step=step_command("studio_uv"),
        capture=get_studio_capture_dir,
        template=TEMPLATE_ARGS,
        uv_size=PRIOR_MAP_SIZE,
    log:
        "logs/studio_uv/{subject}.log",
    benchmark:
        "results/benchmarks/studio_uv/{subject}.tsv"
    conda:
        ENV
    threads: 1  # the appearance code runs torch on one thread (faster than two on shared cores)
    shell:
        "{params.step} --subject {wildcards.subject} --capture {params.capture} --track {input.track} "
        "{params.template} --uv-size {params.uv_size} --out {output.uv} --threads {threads} 2> {log}"
