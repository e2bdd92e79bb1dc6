"""The latent of a ground-truth labelling, q(z | cloud, labelling): training the latent as a conditional VAE.

Trained on its best latent (implicit maximum likelihood), the runtime's z covers rare fractures as readily as common
ones: it split the sample bottle's body in 5 of 10 seeds, where nearly every simulated impact cuts the neck. A
conditional VAE (Sohn, Lee, Yan 2015) fits the frequencies instead. This encoder reads the labelling and gives the
latent that explains it. The loss is the labelling's loss at a z drawn from that posterior, plus β × KL(q ‖ N(0, I)).
The KL makes the posteriors of all labellings fill the prior together, each as much as it is drawn. So z ~ N(0, I)
at runtime gives a fracture about as often as the physics does.

Only training uses the encoder. The runtime draws z from the prior (usdfrac.model.seed_latent); exported weights
hold no encoder.
"""
from __future__ import annotations

import torch
from torch import nn


class LabellingEncoder(nn.Module):
    """(mean, log variance) of q(z | cloud, labelling) from the backbone's features of the pieces and their groups.

    Each group is the mean of its pieces' encodings and its share of the cloud's pieces; the cloud is the mean of
    its groups, so the encoding does not depend on how the groups are numbered."""

    def __init__(self, width: int, latent_dim: int, hidden: int = 64):
        super().__init__()
        self.piece = nn.Sequential(nn.Linear(width, hidden), nn.ReLU(), nn.Linear(hidden, hidden))
        self.group = nn.Sequential(nn.Linear(hidden + 1, hidden), nn.ReLU(), nn.Linear(hidden, hidden), nn.ReLU())
        self.out = nn.Linear(hidden, 2 * latent_dim)

    def forward(self, x: torch.Tensor, labels: torch.Tensor, batch: torch.Tensor,
                n_clouds: int) -> tuple[torch.Tensor, torch.Tensor]:
        """x (n, width) backbone features of the packed pieces; labels (n,) their ground-truth group in their cloud;
        batch (n,) their cloud. Returns mean and log variance, (B, latent_dim) each."""
        stride = int(labels.max()) + 1
        groups, group_of = torch.unique(batch * stride + labels, return_inverse=True)  # one per (cloud, group)
        cloud_of_group = groups // stride
        pieces = torch.bincount(group_of, minlength=len(groups)).to(x.dtype)  # (G,)
        h = self.piece(x)
        mean = h.new_zeros(len(groups), h.shape[1]).index_add_(0, group_of, h) / pieces[:, None]
        share = pieces / torch.bincount(batch, minlength=n_clouds).to(x.dtype)[cloud_of_group]
        g = self.group(torch.cat([mean, share[:, None]], dim=1))  # (G, hidden)
        per_cloud = torch.bincount(cloud_of_group, minlength=n_clouds).clamp_min(1).to(x.dtype)[:, None]
        cloud = g.new_zeros(n_clouds, g.shape[1]).index_add_(0, cloud_of_group, g) / per_cloud
        mu, log_var = self.out(cloud).chunk(2, dim=-1)
        return mu, log_var.clamp(-10.0, 10.0)


def kl_to_prior(mu: torch.Tensor, log_var: torch.Tensor) -> torch.Tensor:
    """(B,) KL(N(mu, exp(log_var)) ‖ N(0, I)) of each cloud's posterior, in nats."""
    return 0.5 * (mu.square() + log_var.exp() - 1.0 - log_var).sum(dim=-1)
