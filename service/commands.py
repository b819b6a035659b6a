"""The ``ride`` subcommands service/ contributes (pyproject ``[project.entry-points."ride.commands"]``).

Only this module is imported to list them (``ride --help``); each target loads when its command runs.
"""

from ride.commands import Command

serve = Command(
    "service.main:serve_main",
    "the streaming service over gRPC (and HTTP with --http-port): "
    "ride serve --map NAME=PATH.ply [--config FILE] [--set KEY=VALUE]",
    extra="serve",
)
replay = Command(
    "service.main:replay_main",
    "stream a TUM sequence to a server and score it: ride replay SEQ --server ADDR --map NAME; "
    "or run a robot log (rosbag2, .mcap, .bag) here: ride replay LOG --map MAP.ply [--out R.mcap]",
    extra="serve",
)
loadtest = Command(
    "service.loadtest:loadtest_main",
    "concurrent streaming sessions against a server: "
    "ride loadtest --server ADDR --sessions N --fps F --duration S [--json P]",
    extra="serve",
)
demo = Command(
    "service.demo:demo_main",
    "the main job on an embedded default (nothing to download), streamed "
    "through an in-process gRPC server (--local: the runtime directly)",
    extra="serve",
)
