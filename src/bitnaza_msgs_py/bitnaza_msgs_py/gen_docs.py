"""Generate docs/interfaces.md from the contract: ``python -m bitnaza_msgs_py.gen_docs``."""
import argparse
import sys

from bitnaza_msgs_py import contract

HEADER = """# BITNAZA interfaces

Generated from `bitnaza_msgs_py.contract` by `python -m bitnaza_msgs_py.gen_docs --write
docs/interfaces.md`; a test fails when this page and the code disagree. Every name is a
default: remap with `--ros-args -r old:=new`. QoS kinds: `sensor` = best effort, keep last 5
(`qos_profile_sensor_data`, on both ends); `reliable` = reliable, keep last 10;
`diagnostics` = reliable, keep last 10. Units are SI; angles in radians; forces positive in
compression.
"""


def render() -> str:
    """Return the interfaces page as Markdown."""
    lines = [HEADER, '## Topics', '',
             '| topic | type | QoS | publisher | subscribers | content |',
             '|---|---|---|---|---|---|']
    for t in contract.TOPICS:
        lines.append(f'| `{t.name}` | {t.type} | {t.qos} | {t.publishers} | '
                     f'{t.subscribers} | {t.content} |')
    lines += ['', '## Services', '', '| service | type | server | callers | meaning |',
              '|---|---|---|---|---|']
    for t in contract.SERVICES:
        lines.append(f'| `{t.name}` | {t.type} | {t.publishers} | {t.subscribers} | '
                     f'{t.content} |')
    lines += ['', '## `/leg_<i>/funnel_state` record', '',
              'std_msgs/Float64MultiArray; `data[i]` is field i below; '
              '`layout.dim[0].label` lists the names.', '',
              '| index | field | unit | meaning |', '|---|---|---|---|']
    for i, (name, unit, meaning) in enumerate(contract.FUNNEL_STATE_FIELDS):
        lines.append(f'| {i} | `{name}` | {unit} | {meaning} |')
    lines += ['', f'Leg names: {", ".join(contract.LEG_NAMES)}. '
              f'IMU frame: `{contract.IMU_FRAME_ID}`. Body frame: `{contract.BODY_FRAME_ID}`.',
              '']
    return '\n'.join(lines)


def main(argv=None) -> int:
    """Print the page, or write it with --write PATH."""
    parser = argparse.ArgumentParser(description=__doc__)
    parser.add_argument('--write', metavar='PATH')
    args = parser.parse_args(argv)
    text = render()
    if args.write:
        with open(args.write, 'w', encoding='utf-8') as handle:
            handle.write(text)
    else:
        sys.stdout.write(text)
    return 0


if __name__ == '__main__':
    sys.exit(main())
