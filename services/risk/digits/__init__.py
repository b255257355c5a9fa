"""The empirical-Y proof of concept of thesis sec. 7.5 on scikit-learn's 8x8 digits.

Y is the set of digit images the shipped classifier gets right without disturbance, X an
L-infinity pixel disturbance, and the kNN graph over Y lives in a small VAE's latent space.
"""
