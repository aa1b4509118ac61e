"""``fes-station users``: manage the station's accounts from the shell.

``users create`` is how the first administrator comes into being: the API can only be used by
someone who already has an account. ``users reactivate`` and ``users set-password`` let the
person at the station's shell recover an account (a deactivated or forgotten one, the last
administrator's too). A new password is typed at a prompt that does not echo it, or read from
standard input; never given as an argument, which other local users could read.
"""

from __future__ import annotations

import argparse
import getpass
import sys
from collections.abc import Iterator
from contextlib import contextmanager
from typing import TYPE_CHECKING

from control_core.errors import ParameterError
from server.cli.database import add_database_options, station_database
from server.password_lengths import MIN_PASSWORD_LENGTH
from server.roles import Role

if TYPE_CHECKING:
    from sqlalchemy.orm import Session


def register(commands: argparse._SubParsersAction) -> None:
    group = commands.add_parser(
        "users", help="manage user accounts", description="Manage user accounts."
    )
    actions = group.add_subparsers(dest="action", required=True, metavar="ACTION")
    create = actions.add_parser(
        "create",
        help="create a user account",
        description="Create a user account in the station's database (migrating it first). "
        f"Passwords need at least {MIN_PASSWORD_LENGTH} characters.",
    )
    create.add_argument("--username", required=True, help="login name")
    password = create.add_mutually_exclusive_group(required=True)
    password.add_argument("--password", help="the password (visible to other local users)")
    password.add_argument(
        "--password-stdin", action="store_true", help="read the password from standard input"
    )
    create.add_argument(
        "--role", required=True, choices=[role.value for role in Role], help="what the user may do"
    )
    add_database_options(create)
    create.set_defaults(run=run_create_command)

    reactivate = actions.add_parser(
        "reactivate",
        help="let a deactivated user log in again",
        description="Let a deactivated user log in again (tokens issued before the "
        "deactivation stay revoked). Audited as done by the station.",
    )
    reactivate.add_argument("--username", required=True, help="login name")
    add_database_options(reactivate)
    reactivate.set_defaults(run=run_reactivate_command)

    set_password = actions.add_parser(
        "set-password",
        help="give a user a new password",
        description="Give a user a new password, typed twice at a prompt that does not echo "
        f"it (at least {MIN_PASSWORD_LENGTH} characters); the user's tokens stop working. "
        "Audited as done by the station.",
    )
    set_password.add_argument("--username", required=True, help="login name")
    set_password.add_argument(
        "--password-stdin",
        action="store_true",
        help="read the new password from the first line of standard input instead",
    )
    add_database_options(set_password)
    set_password.set_defaults(run=run_set_password_command)


@contextmanager
def _database(args: argparse.Namespace) -> Iterator[Session]:
    """One transaction on the station's database (:func:`station_database`); a service's error
    names the option, not the field, as the shell user knows it."""
    from server.db.errors import AlreadyExistsError, NotFoundError

    try:
        with station_database(args) as db:
            yield db
    except (AlreadyExistsError, NotFoundError) as error:
        raise ParameterError("--username", str(error)) from None
    except ParameterError as error:
        if error.field.startswith("--"):
            raise
        option = "password" if error.field == "new_password" else error.field
        raise ParameterError(f"--{option}", error.reason) from None


def run_create_command(args: argparse.Namespace) -> int:
    from server.services import users

    password = sys.stdin.readline().rstrip("\r\n") if args.password_stdin else args.password
    with _database(args) as db:
        user = users.create_user(
            db, username=args.username, password=password, role=args.role, actor=None
        )
    print(f"created user {user.username!r} with role {user.role.value}")
    return 0


def run_reactivate_command(args: argparse.Namespace) -> int:
    from server.services import users

    with _database(args) as db:
        user = users.reactivate_user(db, args.username, actor=None)
    print(f"user {user.username!r} may log in again")
    return 0


def run_set_password_command(args: argparse.Namespace) -> int:
    from server.services import users

    password = sys.stdin.readline().rstrip("\r\n") if args.password_stdin else _typed_twice()
    with _database(args) as db:
        user = users.reset_password(db, args.username, password, actor=None)
    print(f"new password set for {user.username!r}; their tokens no longer work")
    return 0


def _typed_twice() -> str:
    password = getpass.getpass("New password: ")
    if getpass.getpass("Repeat it: ") != password:
        raise ParameterError("--password", "the two passwords typed differ; nothing changed")
    return password
