"""The symbolic RLED arm model (CasADi), shared by the plant's code generator and the harness."""
