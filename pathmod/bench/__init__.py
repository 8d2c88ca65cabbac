"""Benchmarks behind ``pathmod bench NAME``: each prints a table and writes JSON.

A new benchmark is one module with a ``run(args) -> int`` and one line here.
"""

BENCHMARKS = {
    "paper": "pathmod.bench.paper:run",
    "recorder": "recorder.bench:run",
    "service": "services.bench:run",  # networked repair: overhead and worker scaling (needs zenoh)
    "burst": "services.burst_bench:run",  # a burst of requests on one busy service: retries and waits (needs zenoh)
    "fuzz": "services.fuzz_bench:run",  # every decoder fuzzed, then the live services (needs zenoh)
    "validity": "pathmod.bench.validity:run",
    "compare": "benchmarks.compare:run",  # needs the repository checkout (benchmarks/ is not installed)
    "streaming": "recorder.bench_streaming:run",  # live repair at stop vs batch (needs zenoh)
    "feedback": "recorder.feedback_bench:run",
    "tick": "recorder.tick_bench:run",  # the whole teleop tick at 1 kHz, phase by phase, with the host's floor (needs zenoh)  # the feedback step at 1 kHz, and the scripted operator with it
    "load": "pathmod.bench.load:run",  # scene load time with the default resolution (meshes, arms)
    "faults": "recorder.faults_bench:run",  # a router restart and a 10 s partition: reconnect times, samples lost (needs zenoh)
    "large": "pathmod.bench.large:run",  # the large mesh problem: repair vs OMPL simplify, peak RSS (needs the checkout)
}
