"""Data readers: pairs files, datasets (real pairs with GT, synthetic, HDF5 dumps)."""
