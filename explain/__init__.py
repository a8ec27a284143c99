"""explain: decisions read from recorded runs, rendered as paths through the ontologies."""
