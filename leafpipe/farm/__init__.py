"""Render-farm jobs: the job and its task contract, whatever the farm (:mod:`.job`), its OpenJD bundles
(:mod:`.openjd`) and the task runner (:mod:`.tasks`)."""
