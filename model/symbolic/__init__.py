"""The symbolic model and what is generated from it: the equations (CasADi), the plant's coefficient
vector, equilibria, linearisation and the C emitter.
"""
