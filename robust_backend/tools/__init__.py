"""Console scripts: evaluate, dataset_to_bag, play_bag (and the node in ../node.py)."""
