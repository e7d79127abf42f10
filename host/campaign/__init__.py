"""Monte Carlo campaigns and gain tuning on Dask."""
