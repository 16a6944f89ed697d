# 00_ingest: decode the phone capture, select sharp distinct frames spanning the sweep.
# The stage folder is one directory output (written atomically by the step); it holds
# frames/, linear/, frames.csv, capture.json, manifest.json and, for bundles that carry
# them, provided_landmarks.npz / provided_masks.npz (docs/phone_stages.md).


rule ingest:
    input:
        source=get_ingest_source,
    output:
        ingest=directory("results/subjects/{subject}/00_ingest"),
    params:
        step=step_command("ingest"),
        kind=get_ingest_source_kind,
        source=get_ingest_source_path,
        max_frames=PRESET.ingest_max_frames,
        min_frames=lookup(dpath="ingest/min_frames", within=config),
        working_pixels=PRESET.phone_width * PRESET.phone_height,
    log:
        "logs/ingest/{subject}.log",
    benchmark:
        "results/benchmarks/ingest/{subject}.tsv"
    conda:
        ENV
    threads: lookup(dpath="threads", within=config)
    shell:
        "{params.step} --subject {wildcards.subject} --source-kind {params.kind} "
        "--source {params.source:q} --max-frames {params.max_frames} "
        "--min-frames {params.min_frames} --working-pixels {params.working_pixels} --out {output.ingest} --threads {threads} 2> {log}"
