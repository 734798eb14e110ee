"""The operator-facing applications on top of the libraries: the command line's commands, the
one-process workflows, deployments and their manifests, operations (health, e-stop, certificates), the
evaluation, training, benchmarks and the viewer."""
