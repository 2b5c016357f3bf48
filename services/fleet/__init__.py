"""`./fleet`: the single CLI, the local supervisor (`fleet up`) and the fleet topology."""
