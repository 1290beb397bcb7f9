"""``plcsafe bench ...`` programs that measure more than one service (or none): each prints its
figures beside the machine-speed probe (lab.probe) and JSON with ``--json``."""
