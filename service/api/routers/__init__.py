"""One router per resource: health, studies, trials (and their artifacts), the Pareto
front, the report's figures."""
