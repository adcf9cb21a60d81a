"""Neural modules (torch): DP3 PointNet, dense GAT, text encoders, conditional 1D U-Net."""
