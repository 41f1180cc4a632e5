"""The web UI (viser): raters label pairs side by side, people drive the robot to record
demonstrations, operators watch and launch runs, admins manage raters and export.

A client of the HTTP API only (:mod:`server.client`), with each user's own token; it never
opens the database or imports the trainer. ``fapl web --api URL`` runs it (docs/web.md).
"""
