"""Render-farm jobs: OpenJD bundles (:mod:`.openjd`) and the task runner (:mod:`.tasks`)."""
