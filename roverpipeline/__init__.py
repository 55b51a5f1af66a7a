"""The pipeline around the vision core: the synthetic archive, the artifact store and its
schemas, the stages and flows, training, reports and the `rover-vision` command.

One package, so that no folder on sys.path (a Dask worker's spill folder is called `storage`)
can stand in for one of its parts."""
