"""dsgnet: DSG-Net in torch (model, training, applications), reading acapkit's shards."""

__version__ = "0.1.0"
