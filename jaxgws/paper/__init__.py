"""The seed paper's reproduction: its continuous boundary formulation (CBF), the conic solver it
needs, and the wrench-resistance program that reuses that solver. Never the default path."""
