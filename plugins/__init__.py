"""Built-in sparsity strategies, registered through the `sparsekit.strategies` entry points."""
