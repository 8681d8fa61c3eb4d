"""Probes, oracles and accuracy experiments: each answers one question with a command and a results file
(``experiments/results/*.json``); ``experiments/README.md`` lists them, ``docs/experiments.md`` tells what
they found. Built on the library's public API only; ``tests/experiments`` runs each on tiny input."""
