"""Square MIMO plants (m inputs, m outputs): the stages of the single-input chain for vector relative degree.

analysis: vector relative degree, decoupling matrix b(x), normal form, zero dynamics.
design:   the per-output reference models and observers, B_hat, and the checks of the exact sampled loop.
The reader (toolchain.spec) and the lowering/templates handle both cases; docs/mimo.md is the user's guide.
"""
