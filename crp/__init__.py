"""The learning core: dataset, CRP model, training, runtime policy."""
