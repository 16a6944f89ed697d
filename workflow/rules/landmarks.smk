# Stage 01_landmarks (2D face landmarks and person masks per ingested frame).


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
        min_frames=lookup(dpath="ingest/min_frames", within=config),
    log:
        "logs/landmarks/{subject}.log",
    benchmark:
        "results/benchmarks/landmarks/{subject}.tsv"
    conda:
        ENV
    threads: lookup(dpath="threads", within=config)
    shell:
        "{params.step} --subject {wildcards.subject} --ingest {input.ingest} "
        "--min-frames {params.min_frames} --out {output.landmarks} --threads {threads} 2> {log}"
