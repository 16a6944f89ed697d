# Personalization of the universal prior to a phone scan (URAvatar Sec. 3.3): 08_light_fit (the
# scan's environment as 512 distant lights through the frozen prior). Contracts:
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
        light_fit=directory("results/subjects/{subject}/08_light_fit"),
    params:
        step=step_command("light_fit"),
        iterations=lookup(dpath="light_fit/iterations", within=config),
        frames=lookup(dpath="light_fit/frames", within=config),
        reference=get_reference_environment_arg,
    log:
        "logs/light_fit/{subject}.log",
    benchmark:
        "results/benchmarks/light_fit/{subject}.tsv"
    conda:
        ENV
    threads: config["threads"]
    shell:
        "{params.step} --subject {wildcards.subject} --prior {input.prior} --ingest {input.ingest} "
        "--landmarks {input.landmarks} --head-pose {input.head_pose} --mesh-track {input.mesh_track} "
        "--uv {input.uv} --light-init {input.light_init} --iterations {params.iterations} "
        "--frames {params.frames} {params.reference} --out {output.light_fit} --threads {threads} 2> {log}"
