"""Request bodies of the account routes: new passwords (the policy: ``server.services.users``,
stated in the schema by :data:`server.api.schemas.NewPassword`)."""

from __future__ import annotations

from pydantic import SecretStr

from server.api.schemas import NewPassword, RequestModel


class OwnPasswordChange(RequestModel):
    """A user's new password, with their current one as proof."""

    current_password: SecretStr
    new_password: NewPassword


class PasswordReset(RequestModel):
    """A new password an administrator gives another user."""

    new_password: NewPassword
