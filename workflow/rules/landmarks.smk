# Stage 01_landmarks (2D face landmarks and person masks per ingested frame), and the importer
# that turns a Goliath phone capture into a capture bundle for ingest.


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


rule landmarks:
    input:
        ingest="results/subjects/{subject}/00_ingest",
    output:
        landmarks=report(
            directory("results/subjects/{subject}/01_landmarks"),
            patterns=["{figure,overlay}.png"],
            caption="../report/landmarks_overlay.rst",
            category="Phone scan",
            subcategory="{subject}",
        ),
    params:
        step=step_command("landmarks"),
        min_frames=config["ingest"]["min_frames"],
    log:
        "logs/landmarks/{subject}.log",
    benchmark:
        "results/benchmarks/landmarks/{subject}.tsv"
    conda:
        ENV
    threads: config["threads"]
    shell:
        "{params.step} --subject {wildcards.subject} --ingest {input.ingest} "
        "--min-frames {params.min_frames} --out {output.landmarks} --threads {threads} 2> {log}"
