# The synthetic capture world: procedural environments, phone-scan subjects, studio captures.


rule synth_environment:
    output:
        exr="results/synthetic/environments/{env}.exr",
        preview="results/synthetic/environments/{env}.png",
        manifest="results/synthetic/environments/{env}.manifest.json",
    params:
        step=step_command("synth_environment"),
        width=PRESET.environment_width,
        seed=lambda wildcards: PROCEDURAL_ENVIRONMENTS.index(wildcards.env),
    log:
        "logs/synth_environment/{env}.log",
    benchmark:
        "results/benchmarks/synth_environment/{env}.tsv"
    conda:
        ENV
    threads: 1
    shell:
        "{params.step} --name {wildcards.env} --seed {params.seed} "
        "--width {params.width} --exr {output.exr} --preview {output.preview} "
        "--manifest {output.manifest} --threads {threads} 2> {log}"


rule synth_phone:
    input:
        environment=get_phone_environment,
        heldout=get_heldout_environments,
    output:
        capture=directory("results/synthetic/phone/{subject}/capture"),
        ground_truth=directory("results/synthetic/phone/{subject}/ground_truth"),
        heldout=directory("results/synthetic/phone/{subject}/heldout"),
        sheet=report(
            "results/synthetic/phone/{subject}/contact_sheet.png",
            caption="../report/phone_contact_sheet.rst",
            category="Synthetic world",
            subcategory="{subject}",
        ),
        manifest="results/synthetic/phone/{subject}/manifest.json",
    params:
        step=step_command("synth_phone"),
        seed=get_synthetic_seed(SUBJECTS),
        capture=lambda wildcards: SUBJECTS.loc[wildcards.subject, "capture"],
        environment=get_phone_environment_arg,
        heldout=get_heldout_args,
        preset=PRESET_JSON,
        transport=lookup(dpath="synthetic/light_transport", within=config),
        spp=lookup(dpath="synthetic/path_traced_spp", within=config),
        out=lambda wildcards, output: Path(output.manifest).parent,
    log:
        "logs/synth_phone/{subject}.log",
    benchmark:
        "results/benchmarks/synth_phone/{subject}.tsv"
    conda:
        ENV
    threads: lookup(dpath="threads", within=config)
    shell:
        "{params.step} --subject {wildcards.subject} --seed {params.seed} --capture {params.capture} "
        "--environment {params.environment} {params.heldout} --preset-json {params.preset:q} "
        "--light-transport {params.transport} --path-traced-spp {params.spp} "
        "--out {params.out} --threads {threads} 2> {log}"


rule synth_studio:
    output:
        capture=directory("results/synthetic/studio/{subject}/capture"),
        ground_truth=directory("results/synthetic/studio/{subject}/ground_truth"),
        sheet=report(
            "results/synthetic/studio/{subject}/contact_sheet.png",
            caption="../report/studio_contact_sheet.rst",
            category="Synthetic world",
            subcategory="studio",
        ),
        manifest="results/synthetic/studio/{subject}/manifest.json",
    params:
        step=step_command("synth_studio"),
        seed=get_synthetic_seed(STUDIO),
        preset=PRESET_JSON,
        out=lambda wildcards, output: Path(output.manifest).parent,
    log:
        "logs/synth_studio/{subject}.log",
    benchmark:
        "results/benchmarks/synth_studio/{subject}.tsv"
    conda:
        ENV
    threads: lookup(dpath="threads", within=config)
    shell:
        "{params.step} --subject {wildcards.subject} --seed {params.seed} "
        "--preset-json {params.preset:q} --out {params.out} --threads {threads} 2> {log}"
