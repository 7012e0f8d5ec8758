#!/usr/bin/env bash
# What limits this machine's timing for msmd (docs/service.md, "Real-time tuning").
#
#   scripts/rt-check.sh [options]
#
# Reads the kernel's preemption model, the boot command line (isolcpus, nohz_full, rcu_nocbs),
# CPU frequency governors, SMT, irqbalance, RT throttling, clock source and idle driver, then
# runs cyclictest at the daemon's SCHED_FIFO priority and period and prints a summary. With
# --socket it also prints the running daemon's own wake-latency figures beside cyclictest's.
#
# Options:
#   --duration S      cyclictest run time in seconds (default 30; 0 skips cyclictest)
#   --config PATH     take priority, rate and CPU from this msmd config ([loop] priority,
#                     rate_hz, cpu); default /etc/msmd/msmd.toml, else the built-in defaults
#   --priority P      SCHED_FIFO priority (overrides the config; 1..99)
#   --interval US     period in microseconds (overrides 1e6 / rate_hz)
#   --cpu N           pin cyclictest to CPU N (overrides [loop] cpu)
#   --load            keep every CPU busy with a user-space load while cyclictest runs
#   --socket PATH     a running msmd's control socket: add `msmctl status --json` figures
#   --msmctl PATH     the msmctl binary (default: msmctl on PATH, else target/*/msmctl)
#   --install         apt-get install rt-tests when cyclictest is missing (root only); without
#                     it a missing cyclictest is reported with the command that installs it
#   --no-install      the default (kept for older callers): install nothing
#   -h, --help        this text
#
# Exit status: 0 when the checks ran (findings are printed, not failures), 1 when cyclictest
# or msmctl could not be run, 2 on bad arguments.
set -euo pipefail

die() {
    echo "rt-check.sh: error: $*" >&2
    exit 2
}
usage() { sed -n '2,/^set -euo/p' "$0" | sed -e '$d' -e 's/^# \{0,1\}//'; }

repo=$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)
duration=30
config=
priority=
interval=
cpu=
load=0
socket=
msmctl=
auto_install=0

need_arg() { [ "$2" -ge 2 ] || die "$1 needs a value"; }
while [ $# -gt 0 ]; do
    case $1 in
    --duration) need_arg "$1" $#; duration=$2; shift ;;
    --config) need_arg "$1" $#; config=$2; shift ;;
    --priority) need_arg "$1" $#; priority=$2; shift ;;
    --interval) need_arg "$1" $#; interval=$2; shift ;;
    --cpu) need_arg "$1" $#; cpu=$2; shift ;;
    --load) load=1 ;;
    --socket) need_arg "$1" $#; socket=$2; shift ;;
    --msmctl) need_arg "$1" $#; msmctl=$2; shift ;;
    --install) auto_install=1 ;;
    --no-install) auto_install=0 ;;
    -h | --help) usage; exit 0 ;;
    *) die "unknown option '$1' (see --help)" ;;
    esac
    shift
done

is_uint() { [[ $1 =~ ^[0-9]+$ ]]; }
is_uint "$duration" || die "--duration must be whole seconds, got '$duration'"

# [loop] values from a TOML config: the first `key = value` inside [loop], comments dropped.
loop_key() {
    awk -v key="$1" '
        /^[[:space:]]*\[/ { inside = ($0 ~ /^[[:space:]]*\[loop\][[:space:]]*(#.*)?$/); next }
        inside {
            line = $0; sub(/#.*/, "", line)
            if (match(line, "^[[:space:]]*" key "[[:space:]]*=")) {
                v = substr(line, RLENGTH + 1); gsub(/[[:space:]"]/, "", v); print v; exit
            }
        }' "$2"
}

if [ -z "$config" ]; then
    if [ -f /etc/msmd/msmd.toml ]; then
        config=/etc/msmd/msmd.toml
    else
        config=$repo/config/msmd.toml
    fi
fi
[ -f "$config" ] || die "config '$config' does not exist"
rate_hz=$(loop_key rate_hz "$config")
[ -n "$rate_hz" ] || rate_hz=$(loop_key rate_hz "$repo/config/msmd.toml")
[ -n "$priority" ] || priority=$(loop_key priority "$config")
[ -n "$priority" ] || priority=$(loop_key priority "$repo/config/msmd.toml")
[ -n "$cpu" ] || cpu=$(loop_key cpu "$config")
if [ -z "$interval" ]; then
    interval=$(awk -v r="$rate_hz" 'BEGIN { if (r + 0 <= 0) exit 1; printf "%d", 1e6 / r + 0.5 }') ||
        die "[loop] rate_hz in $config is not a positive number: '$rate_hz'"
fi
if ! is_uint "$priority" || [ "$priority" -lt 1 ] || [ "$priority" -gt 99 ]; then
    die "priority must be 1..99, got '$priority'"
fi
if ! is_uint "$interval" || [ "$interval" -lt 50 ]; then
    die "--interval must be >= 50 us, got '$interval'"
fi
[ -z "$cpu" ] || is_uint "$cpu" || die "--cpu must be a CPU number, got '$cpu'"
ncpu=$(getconf _NPROCESSORS_ONLN)
[ -z "$cpu" ] || [ "$cpu" -lt "$ncpu" ] || die "CPU $cpu does not exist (this machine has $ncpu online)"

findings=()
finding() { findings+=("$1"); }
row() { printf '  %-22s %s\n' "$1" "$2"; }
read_or() { if [ -r "$1" ]; then tr -d '\n' <"$1"; else printf '%s' "$2"; fi; }

echo "msmd rt-check: $(uname -n), $(date -u +%Y-%m-%dT%H:%M:%SZ)"
echo "config: $config (priority $priority, period ${interval} us${cpu:+, cpu $cpu})"
echo
echo "Kernel"
kver=$(uname -r)
kbuild=$(uname -v)
row "release" "$kver"
row "build" "$kbuild"
kconfig=
for f in "/boot/config-$kver" /proc/config.gz; do
    if [ -r "$f" ]; then
        case $f in
        *.gz) kconfig=$(zcat "$f" 2>/dev/null || true) ;;
        *) kconfig=$(cat "$f") ;;
        esac
        row "config" "$f"
        break
    fi
done
model=unknown
if [ "$(read_or /sys/kernel/realtime 0)" = 1 ] || [[ $kbuild == *PREEMPT_RT* ]] ||
    grep -q '^CONFIG_PREEMPT_RT=y' <<<"$kconfig"; then
    model="PREEMPT_RT (fully preemptible)"
elif [[ $kbuild == *PREEMPT_DYNAMIC* ]] || grep -q '^CONFIG_PREEMPT_DYNAMIC=y' <<<"$kconfig"; then
    dyn=$(read_or /sys/kernel/debug/sched/preempt "")
    chosen=$(sed -n 's/.*(\([a-z]*\)).*/\1/p' <<<"$dyn")
    cmd_preempt=$(tr ' ' '\n' </proc/cmdline | sed -n 's/^preempt=//p')
    build_default=
    if grep -q '^CONFIG_PREEMPT=y' <<<"$kconfig"; then
        build_default=full
    elif grep -q '^CONFIG_PREEMPT_LAZY=y' <<<"$kconfig"; then
        build_default=lazy
    elif grep -q '^CONFIG_PREEMPT_VOLUNTARY=y' <<<"$kconfig"; then
        build_default=voluntary
    elif grep -q '^CONFIG_PREEMPT_NONE=y' <<<"$kconfig"; then
        build_default=none
    fi
    if [ -n "$chosen" ]; then
        mode="$chosen (from /sys/kernel/debug/sched/preempt)"
    elif [ -n "$cmd_preempt" ]; then
        mode="$cmd_preempt (preempt= on the command line)"
    elif [ -n "$build_default" ]; then
        mode="$build_default (the build default; no preempt= given)"
    else
        mode="unknown (no debugfs, no preempt=, no kernel config)"
    fi
    model="PREEMPT_DYNAMIC, mode $mode"
    case $mode in
    full* | unknown*) ;;
    *) finding "preemption mode is ${mode%% *}: boot with preempt=full for shorter kernel latencies" ;;
    esac
elif [[ $kbuild == *PREEMPT* ]] || grep -q '^CONFIG_PREEMPT=y' <<<"$kconfig"; then
    model="PREEMPT (low-latency desktop)"
elif grep -q '^CONFIG_PREEMPT_VOLUNTARY=y' <<<"$kconfig"; then
    model="PREEMPT_VOLUNTARY"
elif grep -q '^CONFIG_PREEMPT_NONE=y' <<<"$kconfig"; then
    model="PREEMPT_NONE (server)"
fi
row "preemption" "$model"
case $model in
PREEMPT_RT*) ;;
*) finding "kernel is not PREEMPT_RT: expect occasional wake-ups late by 100 us..ms under load (Debian: linux-image-rt-amd64)" ;;
esac
if command -v systemd-detect-virt >/dev/null; then
    virt=$(systemd-detect-virt 2>/dev/null || true)
    row "virtualization" "${virt:-none}"
    case ${virt:-none} in
    none) ;;
    *) finding "running under virtualization ($virt): the hypervisor adds latency no guest setting removes" ;;
    esac
fi

echo
echo "Boot command line"
cmdline=$(cat /proc/cmdline)
for key in isolcpus nohz_full rcu_nocbs irqaffinity threadirqs idle intel_idle.max_cstate processor.max_cstate mitigations; do
    val=$(tr ' ' '\n' <<<"$cmdline" | awk -v k="$key" '$0 == k { print "(set)"; exit } index($0, k "=") == 1 { print substr($0, length(k) + 2); exit }')
    row "$key" "${val:-(not set)}"
done
if ! grep -qw 'isolcpus=[^ ]*' <<<"$cmdline" && ! grep -q 'nohz_full=' <<<"$cmdline"; then
    finding "no isolcpus/nohz_full: the control thread shares its CPU with everything else (e.g. isolcpus=1 nohz_full=1 rcu_nocbs=1 and [loop] cpu = 1)"
fi

echo
echo "CPUs ($ncpu online)"
governors=$({ cat /sys/devices/system/cpu/cpu*/cpufreq/scaling_governor 2>/dev/null || true; } | sort | uniq -c | awk '{printf "%s%s x%s", sep, $2, $1; sep=", "}')
row "governor" "${governors:-no cpufreq (firmware- or hypervisor-controlled)}"
if [ -n "$governors" ] && grep -qv performance <<<"$(cat /sys/devices/system/cpu/cpu*/cpufreq/scaling_governor)"; then
    finding "CPU governor is not 'performance' everywhere ($governors): frequency ramps add wake-up latency"
fi
smt=$(read_or /sys/devices/system/cpu/smt/control "unknown")
smt_active=$(read_or /sys/devices/system/cpu/smt/active "?")
row "SMT" "control $smt, active $smt_active"
[ "$smt_active" != 1 ] || finding "SMT is active: a sibling hyperthread slows the control thread (nosmt, or isolate both siblings)"
row "idle driver" "$(read_or /sys/devices/system/cpu/cpuidle/current_driver none)"
deepest=$({ cat /sys/devices/system/cpu/cpu0/cpuidle/state*/latency 2>/dev/null || true; } | sort -n | tail -n1)
if [ -n "$deepest" ]; then
    row "deepest C-state" "$deepest us exit latency (msmd and cyclictest hold /dev/cpu_dma_latency at 0)"
else
    row "deepest C-state" "n/a (no cpuidle states)"
fi
row "clocksource" "$(read_or /sys/devices/system/clocksource/clocksource0/current_clocksource unknown)"
case $(read_or /sys/devices/system/clocksource/clocksource0/current_clocksource tsc) in
tsc | arch_sys_counter | kvm-clock) ;;
*) finding "slow clocksource: clock_gettime costs microseconds (check the TSC)" ;;
esac

echo
echo "Scheduler"
rt_runtime=$(read_or /proc/sys/kernel/sched_rt_runtime_us "?")
rt_period=$(read_or /proc/sys/kernel/sched_rt_period_us "?")
row "RT throttling" "sched_rt_runtime_us=$rt_runtime of sched_rt_period_us=$rt_period"
if [ "$rt_runtime" != -1 ] && [ "$rt_runtime" != "?" ]; then
    row "" "(RT tasks get at most $((rt_runtime * 100 / rt_period))% of each CPU; msmd needs far less, a runaway loop is caught)"
fi
if pgrep -x irqbalance >/dev/null 2>&1; then
    row "irqbalance" "running"
    finding "irqbalance is running: it may move device interrupts onto the control CPU (IRQBALANCE_BANNED_CPULIST, or stop it)"
else
    row "irqbalance" "not running"
fi
row "RLIMIT_RTPRIO" "$(ulimit -r) for this shell (the unit sets LimitRTPRIO=99 for msmd)"

cyc_status=0
cyc_p50='' cyc_p99='' cyc_p999='' cyc_max='' cyc_avg='' cyc_min='' cyc_total='' cyc_over=''
if [ "$duration" -gt 0 ]; then
    if ! command -v cyclictest >/dev/null && [ $auto_install -eq 1 ]; then
        echo
        if [ "$(id -u)" -ne 0 ]; then
            echo "--install: not root, so rt-tests (cyclictest) is not installed"
        elif ! command -v apt-get >/dev/null; then
            echo "--install: no apt-get here; install cyclictest (rt-tests) with the system's package manager"
        else
            echo "installing rt-tests (cyclictest) with apt-get (--install)"
            DEBIAN_FRONTEND=noninteractive apt-get install -y -qq rt-tests >/dev/null 2>&1 ||
                { apt-get update -qq >/dev/null 2>&1 && DEBIAN_FRONTEND=noninteractive apt-get install -y -qq rt-tests >/dev/null 2>&1; } || true
        fi
    fi
    echo
    if ! command -v cyclictest >/dev/null; then
        echo "cyclictest: not installed; skipped. Install it: apt-get install rt-tests"
        echo "            (or run again with --install, as root)"
        cyc_status=1
    else
        hist_max=10000
        out=$(mktemp)
        err=$(mktemp)
        load_pids=()
        cleanup() {
            for p in "${load_pids[@]}"; do kill "$p" 2>/dev/null || true; done
            rm -f "$out" "$err"
        }
        trap cleanup EXIT
        if [ $load -eq 1 ]; then
            for _ in $(seq "$ncpu"); do
                (while :; do :; done) &
                load_pids+=($!)
            done
        fi
        args=(--mlockall --policy=fifo "--priority=$priority" "--interval=$interval" --threads=1
            "--duration=${duration}s" "--histogram=$hist_max" --quiet)
        [ -z "$cpu" ] || args+=("--affinity=$cpu")
        if [ $load -eq 1 ]; then
            echo "cyclictest ${args[*]} (with $ncpu busy loops)"
        else
            echo "cyclictest ${args[*]}"
        fi
        ran=0
        if cyclictest "${args[@]}" >"$out" 2>"$err"; then
            ran=1
        fi
        if [ $ran -eq 1 ]; then
            eval "$(awk '
                /^[0-9]+[ \t]+[0-9]+/ { n[$1 + 0] = $2 + 0; next }
                /^# Total:/ { total = $3 + 0 }
                /^# Min Latencies:/ { min = $4 + 0 }
                /^# Avg Latencies:/ { avg = $4 + 0 }
                /^# Max Latencies:/ { max = $4 + 0 }
                /^# Histogram Overflows:/ { over = $4 + 0 }
                END {
                    split("0.5 0.99 0.999", q, " "); split("p50 p99 p999", name, " ")
                    for (i = 1; i <= 3; i++) {
                        need = q[i] * total; c = 0; v = ">" '"$hist_max"'
                        for (b = 0; b < '"$hist_max"'; b++) { c += n[b]; if (c >= need) { v = b; break } }
                        printf "cyc_%s=%s\n", name[i], v
                    }
                    printf "cyc_total=%d cyc_min=%d cyc_avg=%d cyc_max=%d cyc_over=%d\n", total, min, avg, max, over
                }' "$out")"
            if [ "${cyc_total:-0}" -eq 0 ]; then
                echo "cyclictest: ran but recorded no cycles:"
                cat "$err" "$out" | head -n 20
                cyc_status=1
            fi
        else
            echo "cyclictest failed:"
            head -n 20 "$err"
            cyc_status=1
            if grep -qi 'unable to change scheduling policy' "$err"; then
                echo "(SCHED_FIFO at priority $priority needs root, CAP_SYS_NICE or RLIMIT_RTPRIO >= $priority)"
            fi
        fi
    fi
fi

d_p50='' d_p99='' d_p999='' d_max='' d_extra=''
d_status=0
if [ -n "$socket" ]; then
    if [ -z "$msmctl" ]; then
        if command -v msmctl >/dev/null; then
            msmctl=$(command -v msmctl)
        else
            for c in "$repo/target/release/msmctl" "$repo/target/debug/msmctl"; do
                [ -x "$c" ] && { msmctl=$c; break; }
            done
        fi
    fi
    echo
    if [ -z "$msmctl" ] || [ ! -x "$msmctl" ]; then
        echo "msmctl: not found (use --msmctl PATH); daemon figures skipped"
        d_status=1
    elif ! json=$(MSMD_SOCKET=$socket "$msmctl" status --json 2>&1); then
        echo "msmctl status --json on $socket failed: $json"
        d_status=1
    elif ! command -v python3 >/dev/null; then
        echo "msmd status (python3 missing, raw JSON): $json"
    else
        if parsed=$(python3 -c '
import json, sys
s = json.loads(sys.stdin.read())
s = s.get("status", s)
loop = s["loop"]
w = loop["wake_latency_us"]
c = loop.get("cycle_time_us", {})
rt = s.get("realtime", {})
print("d_p50=%g d_p99=%g d_p999=%g d_max=%g" % (w["p50"], w["p99"], w["p999"], w["max"]))
extra = "rate %g Hz, %d cycles, %d overruns; cycle time p99 %s us, max %s us; fifo=%s priority=%s mlocked=%s cpu=%s" % (
    loop.get("rate_hz", 0), loop.get("cycles", 0), loop.get("overruns", 0), c.get("p99", "?"), c.get("max", "?"),
    rt.get("fifo", "?"), rt.get("priority", "?"), rt.get("mlocked", "?"), rt.get("cpu", "?"))
print("d_extra=" + json.dumps(extra))
' <<<"$json" 2>&1); then
            eval "$parsed"
        else
            echo "msmctl status --json gave no loop.wake_latency_us: $parsed"
            d_status=1
        fi
    fi
fi

echo
echo "Summary: wake-up latency, us (how late the periodic thread woke)"
printf '  %-34s %8s %8s %8s %8s\n' "" p50 p99 p99.9 max
if [ -n "$cyc_total" ] && [ "${cyc_total:-0}" -gt 0 ]; then
    printf '  %-34s %8s %8s %8s %8s\n' "cyclictest P$priority ${interval}us ${duration}s" "$cyc_p50" "$cyc_p99" "$cyc_p999" "$cyc_max"
    echo "    ($cyc_total cycles, min $cyc_min, avg $cyc_avg, $cyc_over over $hist_max us)"
fi
if [ -n "$d_p50" ]; then
    printf '  %-34s %8s %8s %8s %8s\n' "msmd ($socket)" "$d_p50" "$d_p99" "$d_p999" "$d_max"
    echo "    ($d_extra)"
fi
period_budget=$((interval / 2))
if [ -n "$cyc_max" ] && [ "$cyc_max" -gt "$period_budget" ]; then
    finding "cyclictest max ${cyc_max} us exceeds half the ${interval} us period: expect overruns at this rate"
fi
echo
if [ ${#findings[@]} -eq 0 ]; then
    echo "Nothing found that limits timing."
else
    echo "What limits timing here:"
    for f in "${findings[@]}"; do echo "  - $f"; done
fi
[ $cyc_status -eq 0 ] && [ $d_status -eq 0 ]
