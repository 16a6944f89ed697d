# The importers: a Goliath phone capture (…--iPhone/Heads) into a capture bundle for ingest, and
# a Goliath relightable head capture (m--…--Head) into a studio capture bundle for the corpus
# (docs/phone_stages.md, docs/studio_capture.md). Subjects whose sheet row names such a source.


rule import_goliath_phone:
    input:
        heads=get_goliath_heads,
    output:
        capture=directory("results/imports/{subject}/capture"),
    params:
        step=step_command("import_goliath_phone"),
    log:
        "logs/import_goliath_phone/{subject}.log",
    benchmark:
        "results/benchmarks/import_goliath_phone/{subject}.tsv"
    conda:
        ENV
    threads: 1
    shell:
        "{params.step} --heads {input.heads:q} --subject {wildcards.subject} "
        "--out {output.capture} --threads {threads} 2> {log}"


rule import_goliath_studio:
    input:
        capture=get_goliath_studio_path,
    output:
        bundle=directory("results/imports/{subject}/studio"),
    params:
        step=step_command("import_goliath_studio"),
        max_size=max(PRESET.studio_width, PRESET.studio_height),
    log:
        "logs/import_goliath_studio/{subject}.log",
    benchmark:
        "results/benchmarks/import_goliath_studio/{subject}.tsv"
    conda:
        ENV
    threads: 1
    shell:
        "{params.step} --subject {wildcards.subject} --capture {input.capture:q} "
        "--max-size {params.max_size} --out {output.bundle} --threads {threads} 2> {log}"
