"""bridge.transport.zenoh_config and ``mavguard router`` arguments: what the builders
produce and what they refuse (one line, exit 2, before any router opens)."""

from __future__ import annotations

import json
from pathlib import Path

import pytest

from agents.errors import ConfigError
from bridge.transport.zenoh_config import (
    Tls,
    UserPassword,
    client_config,
    read_credentials,
    router_config,
    to_zenoh,
)
from tools import cli


@pytest.fixture
def files(tmp_path: Path) -> dict[str, Path]:
    """Placeholder PEM paths (the builders check they exist; zenoh reads them on open)
    and a credentials file."""
    out = {}
    for name in ("cert", "key", "ca"):
        out[name] = tmp_path / f"{name}.pem"
        out[name].write_text("not read by the builders\n")
    out["users"] = tmp_path / "users.txt"
    out["users"].write_text("# deployment users\nr1:pw1\n\nu1:pw:with:colons\n")
    out["pwfile"] = tmp_path / "pw.txt"
    out["pwfile"].write_text("pw1\n")
    return out


def test_router_config_nests_tls_and_auth_as_zenoh_does(files: dict[str, Path]) -> None:
    tls = Tls(files["cert"], files["key"], files["ca"])
    auth = UserPassword("r1", "pw1", files["users"])
    conf = router_config(["tls/127.0.0.1:7447"], ["tls/10.0.0.2:7447"], tls=tls, auth=auth)
    assert conf["mode"] == "router"
    assert conf["listen"] == {"endpoints": ["tls/127.0.0.1:7447"]}
    assert conf["connect"] == {"endpoints": ["tls/10.0.0.2:7447"]}
    link = conf["transport"]["link"]["tls"]
    assert link["root_ca_certificate"] == str(files["ca"]) and link["enable_mtls"] is True
    assert link["listen_certificate"] == link["connect_certificate"] == str(files["cert"])
    assert link["listen_private_key"] == link["connect_private_key"] == str(files["key"])
    assert conf["transport"]["auth"]["usrpwd"] == {
        "user": "r1", "password": "pw1", "dictionary_file": str(files["users"])}
    assert "pw1" not in repr(auth)
    zconf = json.loads(str(to_zenoh(conf)))  # zenoh took every key; the base is there too
    assert zconf["transport"]["link"]["tls"]["enable_mtls"] is True
    assert zconf["transport"]["auth"]["usrpwd"]["dictionary_file"] == str(files["users"])
    assert zconf["connect"]["endpoints"] == ["tls/10.0.0.2:7447"]
    assert zconf["scouting"]["multicast"]["enabled"] is False


def test_plain_configs_have_no_transport_section() -> None:
    assert "transport" not in router_config(["tcp/127.0.0.1:0"])
    conf = client_config(["tcp/127.0.0.1:7447"], mode="peer", listen=["tcp/127.0.0.1:0"],
                         connect_timeout_s=1.5)
    assert conf["mode"] == "peer" and conf["connect"]["timeout_ms"] == 1500
    assert "transport" not in conf


def test_credentials_are_user_colon_password_lines(files: dict[str, Path],
                                                  tmp_path: Path) -> None:
    assert read_credentials(files["users"]) == {"r1": "pw1", "u1": "pw:with:colons"}
    bad = tmp_path / "bad.txt"
    bad.write_text("r1:pw1\nnocolon\n")
    with pytest.raises(ConfigError, match="line 2: expected user:password"):
        read_credentials(bad)
    bad.write_text("# only a comment\n")
    with pytest.raises(ConfigError, match="no user:password line"):
        read_credentials(bad)


@pytest.mark.parametrize(("build", "says"), [
    (lambda f: router_config([]), "at least one --listen"),
    (lambda f: router_config(["tls/127.0.0.1:7447"]), "needs --tls-cert, --tls-key"),
    (lambda f: router_config(["tcp/127.0.0.1:7447"],
                             tls=Tls(f["cert"], f["key"], f["ca"])),
     "with TLS every endpoint must be tls/"),
    (lambda f: router_config(["tcp/127.0.0.1:7447"], auth=UserPassword("r1", "pw1")),
     "needs --credentials too"),
    (lambda f: client_config([]), "at least one --connect"),
    (lambda f: client_config(["tcp/h:1"], mode="router"), "mode must be client or peer"),
    (lambda f: client_config(["tcp/h:1"], listen=["tcp/127.0.0.1:0"]), "does not listen"),
    (lambda f: client_config(["tcp/h:1"], mode="peer", listen=["tcp/127.0.0.1:0"],
                             auth=UserPassword("u1", "pw")), "needs --credentials too"),
    (lambda f: client_config(["ws/h:1"]), "--connect must look like tcp/HOST:PORT"),
    (lambda f: UserPassword("u1", None), "go together"),
    (lambda f: UserPassword("a:b", "pw"), "without ':'"),
    (lambda f: UserPassword(), "needs --user/--password or --credentials"),
    (lambda f: Tls(f["cert"], f["key"], f["cert"].with_name("nope.pem")),
     "--tls-ca .*no such file"),
])
def test_builders_refuse_what_zenoh_would_not_do(build, says: str,
                                                 files: dict[str, Path]) -> None:
    with pytest.raises(ConfigError, match=says):
        build(files)


@pytest.mark.parametrize(("args", "says"), [
    (["--listen", "tcp/127.0.0.1:0", "--connect", "tcp/127.0.0.1"],
     "--connect 'tcp/127.0.0.1': the port must be 0..65535"),
    (["--listen", "tcp/127.0.0.1:0", "--tls-cert", "{cert}"], "missing --tls-key, --tls-ca"),
    (["--listen", "tls/127.0.0.1:0", "--tls-cert", "{cert}", "--tls-key", "{key}",
      "--tls-ca", "/nonexistent/ca.pem"], "--tls-ca '/nonexistent/ca.pem': no such file"),
    (["--listen", "tcp/127.0.0.1:0", "--user", "r1"], "--user and --password"),
    (["--listen", "tcp/127.0.0.1:0", "--user", "r1", "--password", "pw1"],
     "needs --credentials too"),
    (["--listen", "tcp/127.0.0.1:0", "--credentials", "/nonexistent/users.txt"],
     "no such file"),
    (["--listen", "tcp/127.0.0.1:0", "--user", "r1", "--password-file", "/nonexistent/pw"],
     "--password-file '/nonexistent/pw': no such file"),
])
def test_router_cli_refuses_bad_arguments_in_one_line(
    args: list[str], says: str, files: dict[str, Path], capsys: pytest.CaptureFixture[str]
) -> None:
    argv = [a.format(**{k: str(v) for k, v in files.items()}) for a in args]
    assert cli.main(["router", *argv]) == 2
    out = capsys.readouterr()
    assert says in out.err and len(out.err.strip().splitlines()) == 1, out.err
    assert "listening" not in out.out
