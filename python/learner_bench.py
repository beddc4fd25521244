"""The peer of `cusgail-learner bench`: the same PPO epoch and discriminator
epoch in Python PyTorch, with the same network, batch, minibatch and thread
count, so the two figures can be put side by side in one run.

Network (as cusgail-learner's defaults): tanh MLP policy over the
normalised observation with a bounded Gaussian head (state-independent
log-std), tanh MLP value, tanh MLP discriminator over (observation, scaled
action) with one logit. Losses: PPO clipped surrogate + 0.5 value loss,
advantages normalised per minibatch; BCE + balance penalty 1.5. Adam with
global gradient-norm clipping (0.5 for PPO, 1.0 for the discriminator).

Prints one JSON object: samples/s of each epoch (median of --repeats), or
with --count-flops the matrix-product FLOPs per sample of each pass.
"""

import argparse
import json
import math
import statistics
import time

import torch
from torch import nn
import torch.nn.functional as F


def mlp(inputs, hidden, outputs):
    layers, width = [], inputs
    for h in hidden:
        layers += [nn.Linear(width, h), nn.Tanh()]
        width = h
    if outputs:
        layers.append(nn.Linear(width, outputs))
    return nn.Sequential(*layers)


class ActorCritic(nn.Module):
    def __init__(self, obs_len, hidden, value_hidden):
        super().__init__()
        self.trunk = mlp(obs_len, hidden, 0)
        self.mean = nn.Linear(hidden[-1], 2)
        self.log_std = nn.Parameter(torch.full((2,), -0.5))
        self.value = mlp(obs_len, value_hidden, 1)
        self.register_buffer("mid", torch.tensor([-1.0, 0.0]))
        self.register_buffer("half_range", torch.tensor([5.0, 0.5]))

    def forward(self, obs):
        mean = self.mid + self.half_range * torch.tanh(self.mean(self.trunk(obs)))
        log_std = self.log_std.clamp(-5.0, 1.0).expand_as(mean)
        return mean, log_std, self.value(obs).squeeze(-1)


def log_prob(mean, log_std, actions):
    z = (actions - mean) * torch.exp(-log_std)
    return (-0.5 * z.square() - log_std - 0.5 * math.log(2 * math.pi)).sum(-1)


def ppo_epoch(model, opt, batch, minibatch, clip=0.2):
    obs, actions, old_logp, adv, ret = batch
    n = obs.shape[0]
    order = torch.randperm(n)
    for start in range(0, n, minibatch):
        idx = order[start : start + minibatch]
        a = adv[idx]
        a = (a - a.mean()) / (a.std() + 1e-8)
        mean, log_std, value = model(obs[idx])
        ratio = torch.exp(log_prob(mean, log_std, actions[idx]) - old_logp[idx])
        pg = -torch.min(ratio * a, ratio.clamp(1 - clip, 1 + clip) * a).mean()
        v = 0.5 * (value - ret[idx]).square().mean()
        entropy = (log_std + 0.5 * (1 + math.log(2 * math.pi))).sum(-1).mean()
        loss = pg + 0.5 * v - 0.0 * entropy
        opt.zero_grad()
        loss.backward()
        nn.utils.clip_grad_norm_(model.parameters(), 0.5)
        opt.step()


def discriminator_epoch(disc, opt, batch, minibatch, gradient_penalty, gamma=1.5):
    eo, ea, go, ga = batch
    n = eo.shape[0]
    order = torch.randperm(n)
    for start in range(0, n, minibatch):
        idx = order[start : start + minibatch]
        expert, generated = torch.cat([eo[idx], ea[idx]], 1), torch.cat([go[idx], ga[idx]], 1)
        le = disc(expert).squeeze(-1)
        lg = disc(generated).squeeze(-1)
        bce = F.binary_cross_entropy_with_logits(le, torch.ones_like(le)) + F.binary_cross_entropy_with_logits(
            lg, torch.zeros_like(lg)
        )
        penalty = gamma * (torch.sigmoid(le) - torch.sigmoid(lg)).square().mean()
        loss = bce + penalty
        if gradient_penalty > 0:
            # WGAN-GP on points between the pairs, as cusgail-learner's.
            mix = torch.rand(len(idx), 1)
            between = (mix * expert + (1 - mix) * generated).detach().requires_grad_(True)
            (gradient,) = torch.autograd.grad(disc(between).sum(), between, create_graph=True)
            norm = (gradient.square().sum(1) + 1e-12).sqrt()
            loss = loss + gradient_penalty * (norm - 1).square().mean()
        opt.zero_grad()
        loss.backward()
        nn.utils.clip_grad_norm_(disc.parameters(), 1.0)
        opt.step()


def count_flops(n, model, disc, rollout, pairs, ppo, discriminator):
    """FLOPs per sample of each pass of an iteration, as PyTorch counts them."""
    from torch.utils._python_dispatch import TorchDispatchMode
    from torch.utils.flop_counter import flop_registry

    # FlopCounterMode's own formulas, without its module hooks (they refuse
    # the gradient penalty's autograd.grad on a leaf).
    class Counter(TorchDispatchMode):
        total = 0

        def __torch_dispatch__(self, func, types, args=(), kwargs=None):
            kwargs = kwargs or {}
            out = func(*args, **kwargs)
            formula = flop_registry.get(func._overloadpacket)
            if formula is not None:
                self.total += formula(*args, **kwargs, out_val=out)
            return out

    def flops(fn):
        counter = Counter()
        with counter:
            fn()
        return counter.total / n

    def reward_pass():
        with torch.no_grad():
            disc(torch.cat([pairs[2], pairs[3]], 1))

    def value_pass():
        with torch.no_grad():
            model.value(rollout[0])

    return {
        "reward": flops(reward_pass),
        "value": flops(value_pass),
        "ppo_epoch": flops(ppo),
        "discriminator_epoch": flops(discriminator),
    }


def timed(fn, repeats):
    fn()  # warm-up
    times = []
    for _ in range(repeats):
        start = time.perf_counter()
        fn()
        times.append(time.perf_counter() - start)
    return statistics.median(times)


def main():
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--batch", type=int, default=8192)
    p.add_argument("--minibatch", type=int, default=512)
    p.add_argument("--observation-len", type=int, default=280)
    p.add_argument("--hidden", default="256,256")
    p.add_argument("--threads", type=int, default=2)
    p.add_argument("--repeats", type=int, default=3)
    p.add_argument("--gradient-penalty", type=float, default=0.0, help="WGAN-GP's λ (0: off)")
    p.add_argument(
        "--count-flops",
        action="store_true",
        help="print the matrix-product FLOPs per sample of each pass, counted by FlopCounterMode, and time nothing",
    )
    args = p.parse_args()
    torch.set_num_threads(args.threads)
    torch.manual_seed(0)
    hidden = [int(h) for h in args.hidden.split(",")]
    n, length = args.batch, args.observation_len

    model = ActorCritic(length, hidden, hidden)
    opt = torch.optim.Adam(model.parameters(), lr=3e-4, betas=(0.9, 0.999), eps=1e-8)
    rollout = (
        torch.randn(n, length),
        torch.randn(n, 2),
        torch.full((n,), -1.0),
        torch.randn(n),
        torch.randn(n),
    )
    disc = mlp(length + 2, hidden, 1)
    dopt = torch.optim.Adam(disc.parameters(), lr=1e-4, betas=(0.9, 0.999), eps=1e-8)
    pairs = (torch.randn(n, length), torch.rand(n, 2) * 2 - 1, torch.randn(n, length), torch.rand(n, 2) * 2 - 1)

    ppo = lambda: ppo_epoch(model, opt, rollout, args.minibatch)
    discriminator = lambda: discriminator_epoch(disc, dopt, pairs, args.minibatch, args.gradient_penalty)
    if args.count_flops:
        print(json.dumps(count_flops(n, model, disc, rollout, pairs, ppo, discriminator)))
        return
    ppo_s = timed(ppo, args.repeats)
    disc_s = timed(discriminator, args.repeats)
    print(
        json.dumps(
            {
                "torch": torch.__version__,
                "threads": args.threads,
                "ppo_samples_per_s": n / ppo_s,
                "discriminator_samples_per_s": n / disc_s,
                "combined_samples_per_s": n / (ppo_s + disc_s),
            }
        )
    )


if __name__ == "__main__":
    main()
