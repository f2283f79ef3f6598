"""Outgoing alert webhooks: subscriptions deliver the alerts of their facility, signed, in id order.

* :mod:`app.notify.webhooks.urlpolicy`: which URLs the server may POST to (SSRF guard, checked at every
  connection on the address actually connected to).
* :mod:`app.notify.webhooks.signing`: the ``X-Badgetrack-Signature`` HMAC and the delivery headers.
* :mod:`app.notify.webhooks.worker`: the background delivery loop (cursor per subscription, lease,
  exponential backoff), started by ``badgetrack serve``.
"""
