"""Security of a process swarm: who may connect, and what each may publish (docs/security.md).

| module      | what                                                                                  |
|-------------|---------------------------------------------------------------------------------------|
| identity    | the certificate common-name grammar: ``agent-3.<swarm>``, ``operator-alice.<swarm>`` … |
| keys        | a swarm CA and the certificates it issues, in one key directory (``cryptography``)   |
| acl         | the router's access-control rules, generated from the identities of the swarm         |
| cli         | ``swarm keys init|issue|list|revoke|acl``: thin wrappers, registered by the CLI       |

The Zenoh side (mutual TLS settings, a user's ``--zenoh-config`` as the base) is in
:mod:`swarm.transport.session` (:class:`~swarm.transport.session.TlsFiles`, ``config_for``).
Sequence numbers that a forgery cannot poison (security on or off) are in
:class:`swarm.transport.codec.SequenceTracker`.
"""
