"""The paper's stages as library functions, each cached by its configuration and resumable.

``autoencoder`` (stage 0). Recipes under ``recipes/`` are thin command lines over these.
"""
