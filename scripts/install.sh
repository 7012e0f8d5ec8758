#!/usr/bin/env bash
# Install msmd as a systemd service (docs/service.md, "Install with scripts/install.sh").
#
#   [DESTDIR=/tmp/root] [PREFIX=/usr/local] scripts/install.sh [options]
#
# Options:
#   --uninstall       remove what this script installs; keeps /etc/msmd (your config),
#                     /var/lib/msmd (the logs), the user msmd and its groups, and says so
#   --no-build        do not run cargo; take the binaries from target/release
#   --bin-dir DIR     take the binaries from DIR (implies --no-build), e.g. target/debug
#   --prefix P        same as PREFIX=P (default /usr/local)
#   --unit-dir DIR    where the unit files go (default /etc/systemd/system;
#                     e.g. $PREFIX/lib/systemd/system)
#   -h, --help        this text
#
# Files (below $DESTDIR):
#   $PREFIX/bin/msmd                       0755  stripped (strip(1)): no debug info
#   $PREFIX/bin/msmctl                     0755  stripped
#   $PREFIX/sbin/msmd-udev-rules           0755  writes the udev rules from the configs
#   $UNIT_DIR/msmd.service                 0644  ExecStart, ExecStopPost and Documentation
#   $UNIT_DIR/msmd@.service                0644    rewritten to $PREFIX (below)
#   /etc/udev/rules.d/70-msmd.rules        0644  generated from /etc/msmd/*.toml: device group
#                                                msmd-dev on the configured devices only
#   $PREFIX/share/doc/msmd/service.md      0644
#   $PREFIX/share/doc/msmd/wiring.md       0644
#   $PREFIX/share/doc/msmd/msmd.toml       0644  the built-in defaults, for reference
#   /etc/msmd/msmd.toml                    0644  only if absent: never overwrites a config
#
# The units name /usr/bin/msmd and /usr/share/doc/msmd (the .deb's paths): every
# `Exec*=/usr/bin/msmd` line (ExecStart, ExecStopPost) is rewritten to $PREFIX/bin/msmd and
# the `Documentation=file:///usr/share/doc/msmd/` link to $PREFIX/share/doc/msmd/.
# A /etc/udev/rules.d/60-msmd.rules from an older install (it opened every IIO DAC to the
# socket's group) is removed.
#
# As root without DESTDIR, also the system groups msmd (the socket's users: full access),
# msmd-ro (read-only socket users, with [socket] readonly_group = "msmd-ro") and msmd-dev
# (the devices: the units give it to the service, nobody joins it), and the user msmd.
#
# Idempotent: an unchanged file is not rewritten (same content, mode and mtime), so a second
# run changes nothing.
set -euo pipefail

die() {
    echo "install.sh: error: $*" >&2
    exit 2
}

usage() {
    sed -n '2,/^set -euo/p' "$0" | sed -e '$d' -e 's/^# \{0,1\}//'
}

repo=$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)
destdir=${DESTDIR:-}
prefix=${PREFIX:-/usr/local}
unit_dir=/etc/systemd/system
uninstall=0
build=1
bin_dir=

while [ $# -gt 0 ]; do
    case $1 in
    --uninstall) uninstall=1 ;;
    --no-build) build=0 ;;
    --bin-dir)
        [ $# -ge 2 ] || die "--bin-dir needs a directory"
        bin_dir=$2
        build=0
        shift
        ;;
    --bin-dir=*)
        bin_dir=${1#--bin-dir=}
        build=0
        ;;
    --prefix)
        [ $# -ge 2 ] || die "--prefix needs a path"
        prefix=$2
        shift
        ;;
    --prefix=*) prefix=${1#--prefix=} ;;
    --unit-dir)
        [ $# -ge 2 ] || die "--unit-dir needs a directory"
        unit_dir=$2
        shift
        ;;
    --unit-dir=*) unit_dir=${1#--unit-dir=} ;;
    -h | --help)
        usage
        exit 0
        ;;
    *) die "unknown option '$1' (see --help)" ;;
    esac
    shift
done

case $prefix in
/*) ;;
*) die "PREFIX must be an absolute path, got '$prefix'" ;;
esac
case $unit_dir in
/*) ;;
*) die "--unit-dir must be an absolute path, got '$unit_dir'" ;;
esac
if [ -n "$destdir" ]; then
    case $destdir in
    /*) ;;
    *) die "DESTDIR must be an absolute path, got '$destdir'" ;;
    esac
    destdir=${destdir%/}
fi

bin_path=$prefix/bin
sbin_path=$prefix/sbin
doc_dir=$prefix/share/doc/msmd
udev_dir=/etc/udev/rules.d
config=/etc/msmd/msmd.toml
rules=$udev_dir/70-msmd.rules
legacy_rules=$udev_dir/60-msmd.rules

# The installed files: source, target (without DESTDIR), mode. Binaries are stripped, units
# rewritten, the rules generated (below); the rules come last, after the config is in place.
files=(
    "BIN/msmd|$bin_path/msmd|0755"
    "BIN/msmctl|$bin_path/msmctl|0755"
    "$repo/scripts/msmd-udev-rules|$sbin_path/msmd-udev-rules|0755"
    "UNIT/msmd.service|$unit_dir/msmd.service|0644"
    "UNIT/msmd@.service|$unit_dir/msmd@.service|0644"
    "$repo/docs/service.md|$doc_dir/service.md|0644"
    "$repo/docs/wiring.md|$doc_dir/wiring.md|0644"
    "$repo/config/msmd.toml|$doc_dir/msmd.toml|0644"
    "GEN/70-msmd.rules|$rules|0644"
)

is_root() { [ "$(id -u)" -eq 0 ]; }
live_system() { [ -z "$destdir" ] && is_root && [ -d /run/systemd/system ]; }

units_changed=0
rules_changed=0
note_change() {
    case $1 in
    *.service) units_changed=1 ;;
    *.rules) rules_changed=1 ;;
    esac
}

# install_file SRC TARGET MODE: copy unless the target already has this content and mode.
install_file() {
    local src=$1 target=$2 mode=$3 dst=$destdir$2
    if [ -f "$dst" ] && cmp -s "$src" "$dst" && [ "$(stat -c %a "$dst")" = "${mode#0}" ]; then
        echo "unchanged  $target"
        return
    fi
    install -d -m 0755 "$(dirname "$dst")"
    install -m "$mode" "$src" "$dst"
    echo "installed  $target"
    note_change "$target"
}

do_uninstall() {
    if live_system; then
        local units
        units=$(systemctl list-units --all --plain --no-legend 'msmd.service' 'msmd@*.service' | awk '{print $1}')
        for u in $units; do
            systemctl disable --now "$u" >/dev/null 2>&1 || true
            echo "stopped    $u"
        done
        if systemctl is-enabled --quiet msmd.service 2>/dev/null; then
            systemctl disable msmd.service >/dev/null
            echo "disabled   msmd.service"
        fi
    fi
    local entry target
    for entry in "${files[@]}"; do
        target=${entry#*|}
        target=${target%|*}
        if [ -e "$destdir$target" ] || [ -L "$destdir$target" ]; then
            rm -f "$destdir$target"
            echo "removed    $target"
            note_change "$target"
        fi
    done
    remove_legacy_rules
    if [ -d "$destdir$doc_dir" ] && rmdir "$destdir$doc_dir" 2>/dev/null; then
        echo "removed    $doc_dir/"
    fi
    if live_system; then
        [ $units_changed -eq 0 ] || systemctl daemon-reload
        [ $rules_changed -eq 0 ] || reload_udev
    fi
    echo "kept       /etc/msmd (your configuration) and /var/lib/msmd (the logs);"
    echo "           remove them by hand if you want: rm -r /etc/msmd /var/lib/msmd"
    if [ -z "$destdir" ] && getent passwd msmd >/dev/null; then
        echo "kept       user msmd and groups msmd, msmd-ro, msmd-dev (they own the logs);"
        echo "           remove: userdel msmd; groupdel msmd; groupdel msmd-ro; groupdel msmd-dev"
    fi
}

# udevd may not run (a container, a chroot): then the rules apply from the next boot.
reload_udev() {
    if command -v udevadm >/dev/null && [ -d /run/udev ] && udevadm control --reload 2>/dev/null; then
        udevadm trigger --subsystem-match=iio --subsystem-match=misc --subsystem-match=tty >/dev/null 2>&1 || true
        echo "reloaded   udev rules"
    else
        echo "skipped    udev reload: udevd is not running (the rules apply when it starts)"
    fi
}

# The rules of an older install.sh opened every IIO DAC to the socket's group msmd: remove
# them (only if they are ours, by their first line).
remove_legacy_rules() {
    local dst=$destdir$legacy_rules
    if [ -f "$dst" ] && head -n 1 "$dst" | grep -q '^# udev rules for msmd'; then
        rm -f "$dst"
        echo "removed    $legacy_rules (the old rules: every IIO DAC to group msmd)"
        note_change "$legacy_rules"
    fi
}

if [ $uninstall -eq 1 ]; then
    do_uninstall
    exit 0
fi

if [ $build -eq 1 ]; then
    command -v cargo >/dev/null || die "cargo not found; build elsewhere and use --bin-dir DIR"
    echo "building   cargo build --release --locked --bins"
    (cd "$repo" && cargo build --quiet --release --locked --bins)
fi
if [ -z "$bin_dir" ]; then
    bin_dir=${CARGO_TARGET_DIR:-$repo/target}/release
fi
for b in msmd msmctl; do
    [ -x "$bin_dir/$b" ] || die "no executable $bin_dir/$b (build first, or drop --no-build)"
done
for f in systemd/msmd.service systemd/msmd@.service scripts/msmd-udev-rules docs/service.md \
    docs/wiring.md config/msmd.toml; do
    [ -f "$repo/$f" ] || die "missing $repo/$f"
done

work=$(mktemp -d)
trap 'rm -rf "$work"' EXIT

# Stripped binaries: a release build keeps its debug info ([profile.release] debug = 1), some
# 60 MB per binary that a lab PC does not need.
if command -v strip >/dev/null; then
    for b in msmd msmctl; do
        strip -o "$work/$b" "$bin_dir/$b" || die "strip $bin_dir/$b failed"
    done
else
    echo "note:      strip(1) not found (apt-get install binutils): binaries installed with their debug info"
    for b in msmd msmctl; do cp "$bin_dir/$b" "$work/$b"; done
fi

for u in msmd.service msmd@.service; do
    sed -e "s|^\(Exec[A-Za-z]*\)=/usr/bin/msmd |\1=$bin_path/msmd |" \
        -e "s|file:///usr/share/doc/msmd/|file://$doc_dir/|" \
        "$repo/systemd/$u" >"$work/$u"
    grep -q "^ExecStart=$bin_path/msmd " "$work/$u" || die "could not rewrite ExecStart in systemd/$u"
    grep -q "^ExecStopPost=$bin_path/msmd " "$work/$u" || die "could not rewrite ExecStopPost in systemd/$u"
    ! grep -q "/usr/share/doc/msmd/" "$work/$u" || [ "$doc_dir" = /usr/share/doc/msmd ] ||
        die "could not rewrite Documentation in systemd/$u"
done

# The rules name the devices of every config in /etc/msmd (msmd.toml and the msmd@ RIG.toml
# files); a msmd.toml not yet installed counts as the one about to be.
rule_configs=()
for f in "$destdir"/etc/msmd/*.toml; do
    [ -f "$f" ] && rule_configs+=(--config "$f")
done
[ -e "$destdir$config" ] || rule_configs+=(--config "$repo/config/msmd.toml")
bash "$repo/scripts/msmd-udev-rules" --msmd "$bin_dir/msmd" "${rule_configs[@]}" >"$work/70-msmd.rules" ||
    die "cannot generate $rules from the configs in $destdir/etc/msmd (fix the one named above)"
# The comments name the configs by their paths on the target system.
sed -i -e "s|^# $destdir/etc/msmd/|# /etc/msmd/|" -e "s|^# $repo/config/msmd.toml:|# $config:|" \
    "$work/70-msmd.rules"

for entry in "${files[@]}"; do
    IFS='|' read -r src target mode <<<"$entry"
    case $src in
    BIN/*) src=$work/${src#BIN/} ;;
    UNIT/*) src=$work/${src#UNIT/} ;;
    GEN/*) src=$work/${src#GEN/} ;;
    esac
    install_file "$src" "$target" "$mode"
done
remove_legacy_rules

if [ -e "$destdir$config" ]; then
    echo "kept       $config (exists; never overwritten)"
else
    install -d -m 0755 "$destdir$(dirname "$config")"
    install -m 0644 "$repo/config/msmd.toml" "$destdir$config"
    echo "installed  $config (the defaults: mock backend)"
fi

# ensure_group NAME WHAT
ensure_group() {
    if getent group "$1" >/dev/null; then
        echo "unchanged  group $1"
    else
        groupadd --system "$1"
        echo "created    group $1 ($2)"
    fi
}

if [ -n "$destdir" ]; then
    echo "skipped    user msmd, groups msmd, msmd-ro, msmd-dev: DESTDIR is set (create them on the target system)"
elif ! is_root; then
    echo "skipped    user msmd, groups msmd, msmd-ro, msmd-dev: not root (run again as root, or:"
    echo "           groupadd --system msmd; groupadd --system msmd-ro; groupadd --system msmd-dev;"
    echo "           useradd --system --gid msmd --home-dir /var/lib/msmd --shell /usr/sbin/nologin msmd)"
else
    ensure_group msmd "the socket's users"
    ensure_group msmd-ro "read-only socket users"
    ensure_group msmd-dev "the devices: only the service"
    if getent passwd msmd >/dev/null; then
        echo "unchanged  user msmd"
    else
        useradd --system --gid msmd --home-dir /var/lib/msmd --no-create-home \
            --shell /usr/sbin/nologin --comment "msmd control daemon" msmd
        echo "created    user msmd"
    fi
    members=$(getent group msmd-dev | cut -d: -f4)
    if [ -n "$members" ]; then
        echo "warning:   group msmd-dev has members ($members): they can write the DAQ around the"
        echo "           daemon; the service gets the group from its unit. Remove them: gpasswd -d USER msmd-dev"
    fi
fi

if live_system; then
    if [ $units_changed -eq 1 ]; then
        systemctl daemon-reload
        echo "reloaded   systemd units"
    fi
    [ $rules_changed -eq 0 ] || reload_udev

    echo "next:      usermod -aG msmd YOUR_USER   # the socket and the logs (never msmd-dev)"
    echo "           systemctl enable --now msmd   # or msmd@RIG for /etc/msmd/RIG.toml"
    echo "           after changing a config's [daq]: $sbin_path/msmd-udev-rules --output $rules"
fi
