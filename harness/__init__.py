"""Co-simulation harness: an fmpy master for the RLED plant and the Oya-Su-Kobayashi controller."""
