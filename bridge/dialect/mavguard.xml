<?xml version="1.0"?>
<!--
  mavguard dialect: the swarm monitor's own messages on top of common.xml.

  Message ids 43000-43009 are reserved for mavguard. 42000-42001 were the
  first choice but collide with icarous.xml (ICAROUS_HEARTBEAT,
  ICAROUS_KINEMATIC_BANDS) in pymavlink's all.xml; 43000-43009 collide with
  nothing there (checked by tests/test_bridge_dialect.py).

  Regenerate the python module with `python tools/gen_dialect.py`.
-->
<mavlink>
  <include>common.xml</include>
  <version>3</version>
  <dialect>0</dialect>
  <enums>
    <enum name="MAVGUARD_OUTCOME">
      <description>Outcome of the threshold logic of one agent's monitor for one tick.</description>
      <entry value="0" name="MAVGUARD_OUTCOME_WARMING">
        <description>The monitor is warming up (after start or after a graph change): no decision.</description>
      </entry>
      <entry value="1" name="MAVGUARD_OUTCOME_NONE">
        <description>All residuals below threshold: no attack in the neighbourhood.</description>
      </entry>
      <entry value="2" name="MAVGUARD_OUTCOME_ISOLATED">
        <description>Exactly one neighbour below threshold, all others above: that neighbour (candidate) is isolated.</description>
      </entry>
      <entry value="3" name="MAVGUARD_OUTCOME_OUTSIDE">
        <description>All residuals above threshold: attack outside the neighbourhood or at the observer itself.</description>
      </entry>
      <entry value="4" name="MAVGUARD_OUTCOME_AMBIGUOUS">
        <description>Detected but ambiguous: any other pattern of residuals.</description>
      </entry>
    </enum>
    <enum name="MAVGUARD_ATTACK_CLASS">
      <description>Class of an isolated attack.</description>
      <entry value="0" name="MAVGUARD_ATTACK_CLASS_UNKNOWN">
        <description>Class not determined.</description>
      </entry>
      <entry value="1" name="MAVGUARD_ATTACK_CLASS_NODE">
        <description>Node attack: the suspect's own dynamics deviate.</description>
      </entry>
      <entry value="2" name="MAVGUARD_ATTACK_CLASS_COMM">
        <description>Communication attack: the suspect's broadcast is altered.</description>
      </entry>
    </enum>
  </enums>
  <messages>
    <message id="43000" name="MAVGUARD_TICK">
      <description>Lockstep barrier marker: everything the sender sends for this tick is out. Never passes through attack stages.</description>
      <field type="uint32_t" name="tick">Control tick k of the sender (t = k / rate_hz).</field>
      <extensions/>
      <field type="uint16_t" name="late_ms" units="ms">How late the sender's host started this tick (realtime; 0 on time, and always in lockstep; saturates at 65535). A receiver does not take the sender's late states for an attack on its radio: its host is behind.</field>
    </message>
    <message id="43001" name="MAVGUARD_MONITOR">
      <description>Report of the sender's monitor for one tick: threshold-logic outcome and the residual statistic per suspect (neighbour).</description>
      <field type="uint32_t" name="tick">Tick of the monitor step this report describes.</field>
      <field type="uint8_t" name="outcome" enum="MAVGUARD_OUTCOME">Threshold-logic outcome.</field>
      <field type="uint8_t" name="candidate">Raw isolation suspect (sysid), 0 for none.</field>
      <field type="uint8_t" name="ready">1 when the monitor has finished warming up, else 0.</field>
      <field type="uint8_t" name="count">Number of valid entries in suspects, statistics and thresholds (0..16).</field>
      <field type="uint8_t[16]" name="suspects">Suspect sysid of each residual entry.</field>
      <field type="float[16]" name="statistics">Residual test statistic per suspect.</field>
      <field type="float[16]" name="thresholds">Threshold the statistic is compared with, per suspect.</field>
    </message>
    <message id="43002" name="MAVGUARD_ACCUSATION">
      <description>The accuser has isolated the suspect and asks the swarm to remove it.</description>
      <field type="uint32_t" name="tick">Tick of the isolation decision.</field>
      <field type="uint8_t" name="accuser">Sysid of the accusing agent.</field>
      <field type="uint8_t" name="suspect">Sysid of the accused agent.</field>
      <field type="uint8_t" name="cls" enum="MAVGUARD_ATTACK_CLASS">Attack class.</field>
    </message>
    <message id="43003" name="MAVGUARD_GRAPH">
      <description>The sender removed a node from its communication graph.</description>
      <field type="uint32_t" name="tick">Tick of the graph change.</field>
      <field type="uint8_t" name="removed">Sysid of the removed node.</field>
      <field type="uint8_t" name="count">Number of nodes removed so far, this one included.</field>
    </message>
    <message id="43004" name="MAVGUARD_HELD">
      <description>The sender controlled on held (late) neighbour data in one tick: the acceleration command it applied minus the one the neighbours' states of that tick give. Observers add its effect to their model of the sender (realtime runs), so held data need no filter restart.</description>
      <field type="uint32_t" name="tick">Control tick in which the held data were used.</field>
      <field type="float" name="ax" units="m/s/s">x component of the command difference.</field>
      <field type="float" name="ay" units="m/s/s">y component of the command difference.</field>
      <field type="float" name="az" units="m/s/s">z component of the command difference (0 with two axes).</field>
    </message>
    <message id="43005" name="MAVGUARD_SATURATION">
      <description>The sender's acceleration command of one tick exceeded its limit (max_accel): the command its vehicle applied (limited, direction kept) minus the one it computed. Observers add its effect to their model of the sender, so saturation is part of their exact model. Sent only in ticks whose command saturated.</description>
      <field type="uint32_t" name="tick">Control tick whose command saturated.</field>
      <field type="float" name="ax" units="m/s/s">x component of the applied minus the computed command.</field>
      <field type="float" name="ay" units="m/s/s">y component of the applied minus the computed command.</field>
      <field type="float" name="az" units="m/s/s">z component of the applied minus the computed command (0 with two axes).</field>
    </message>
    <message id="300" name="PROTOCOL_VERSION">
      <description>Version and capability of protocol version. Defined here as the MAVLink standard defines it (pymavlink 2.4.50's common.xml mentions it but lacks it), so a ground station's MAV_CMD_REQUEST_PROTOCOL_VERSION / MAV_CMD_REQUEST_MESSAGE(300) can be answered.</description>
      <field type="uint16_t" name="version">Currently active MAVLink version number * 100: v1.0 is 100, v2.0 is 200, etc.</field>
      <field type="uint16_t" name="min_version">Minimum MAVLink version supported</field>
      <field type="uint16_t" name="max_version">Maximum MAVLink version supported (set to the same value as version by default)</field>
      <field type="uint8_t[8]" name="spec_version_hash">The first 8 bytes (not characters printed in hex!) of the git hash.</field>
      <field type="uint8_t[8]" name="library_version_hash">The first 8 bytes (not characters printed in hex!) of the git hash.</field>
    </message>
  </messages>
</mavlink>
