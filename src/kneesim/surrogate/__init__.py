"""The Kriging surrogate contact model: sampling, static analyses, screening, fitting."""
