"""Reports: built from evaluate and sweep outputs through the files layer (pipeline.artifacts) alone,
rendered as one self-contained HTML page with a Rerun recording; the regression verdicts come from
pipeline.gate. Imports of the pipeline: pipeline.artifacts, pipeline.metrics, pipeline.gate only."""
