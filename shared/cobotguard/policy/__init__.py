"""The P3O policy, deploy side: :mod:`cobotguard.policy.core` (:class:`~cobotguard.policy.core.PolicyCore`: latent,
joint history and the accepted command -> the actor's joint target), the core of ``services/policy``. The network and
its model files are defined once in :mod:`cobotguard.learn.policy` (training imports them too). Imports nothing at
package level: the core imports torch.
"""
