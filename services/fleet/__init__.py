"""`./fleet`, the top floor: the single CLI, the local supervisor (`fleet up`) and the fleet topology.

One job: start, watch and stop the twin's processes and dispatch every sub-command.
Public seam: `cli.COMMANDS` (each sub-command's `add_arguments(parser)` / `run(args)`),
`topology.fleet_topology(FleetOptions)` (the processes and their argv), `acl` (the router's
rule set), `fault_player` (plays a `protocol.faults` scenario). Nothing below imports it.
"""
