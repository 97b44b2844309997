"""kPAM task specs (YAML schema and validation) and the SE(3) solver on proxsuite."""
