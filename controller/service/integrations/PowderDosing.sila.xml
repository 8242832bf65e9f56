<?xml version="1.0" encoding="utf-8" ?>
<Feature SiLA2Version="1.0" FeatureVersion="1.0" MaturityLevel="Draft" Originator="org.powderbot" Category="dispensing"
         xmlns="http://www.sila-standard.org"
         xmlns:xsi="http://www.w3.org/2001/XMLSchema-instance"
         xsi:schemaLocation="http://www.sila-standard.org https://gitlab.com/SiLA2/sila_base/raw/master/schema/FeatureDefinition.xsd">
  <Identifier>PowderDosing</Identifier>
  <DisplayName>Powder Dosing</DisplayName>
  <Description>Weighs out milligrams of a powder into the vial on the balance of a powderbot cell: a robot arm scoops
    the powder under visual feedback and a learned policy pours it until the balance reads the target. Jobs run one at a
    time, in submission order, on the cell's daemon.</Description>
  <Command>
    <Identifier>DispensePowder</Identifier>
    <DisplayName>Dispense Powder</DisplayName>
    <Description>Dispense a target mass of a powder into the vial on the balance and report the weighed mass. The job
      queues behind any other job on the cell. Intermediate responses report the stage and the balance reading while it
      runs. An outcome other than 'ok' is a result, not an error: 'out_of_tolerance' (the mass missed the tolerance),
      'depleted' (refill the source container), 'aborted' (the Abort command or a daemon shutdown) or 'fault' (a device
      fault; the cell is held until Resume).</Description>
    <Observable>Yes</Observable>
    <Parameter>
      <Identifier>Material</Identifier>
      <DisplayName>Material</DisplayName>
      <Description>The powder, by name or alias, as listed in the Materials property (for example 'flour' or 'NaCl').</Description>
      <DataType>
        <Constrained>
          <DataType>
            <Basic>String</Basic>
          </DataType>
          <Constraints>
            <MinimalLength>1</MinimalLength>
            <MaximalLength>100</MaximalLength>
          </Constraints>
        </Constrained>
      </DataType>
    </Parameter>
    <Parameter>
      <Identifier>TargetMass</Identifier>
      <DisplayName>Target Mass</DisplayName>
      <Description>The mass to dispense, in milligrams. The cell's lab file sets the range it accepts.</Description>
      <DataType>
        <Constrained>
          <DataType>
            <Basic>Real</Basic>
          </DataType>
          <Constraints>
            <MinimalExclusive>0</MinimalExclusive>
            <Unit>
              <Label>mg</Label>
              <Factor>0.000001</Factor>
              <Offset>0</Offset>
              <UnitComponent>
                <SIUnit>Kilogram</SIUnit>
                <Exponent>1</Exponent>
              </UnitComponent>
            </Unit>
          </Constraints>
        </Constrained>
      </DataType>
    </Parameter>
    <Parameter>
      <Identifier>Tolerance</Identifier>
      <DisplayName>Tolerance</DisplayName>
      <Description>The accepted absolute error, in milligrams, at most the target mass. 0 means the lab file's default
        tolerance.</Description>
      <DataType>
        <Constrained>
          <DataType>
            <Basic>Real</Basic>
          </DataType>
          <Constraints>
            <MinimalInclusive>0</MinimalInclusive>
            <Unit>
              <Label>mg</Label>
              <Factor>0.000001</Factor>
              <Offset>0</Offset>
              <UnitComponent>
                <SIUnit>Kilogram</SIUnit>
                <Exponent>1</Exponent>
              </UnitComponent>
            </Unit>
          </Constraints>
        </Constrained>
      </DataType>
    </Parameter>
    <Response>
      <Identifier>FinalMass</Identifier>
      <DisplayName>Final Mass</DisplayName>
      <Description>The mass the balance weighed in the vial at the end of the job, in milligrams (0 if nothing was
        weighed, for example after an early fault).</Description>
      <DataType>
        <Basic>Real</Basic>
      </DataType>
    </Response>
    <Response>
      <Identifier>Error</Identifier>
      <DisplayName>Error</DisplayName>
      <Description>Final mass minus target mass, in milligrams.</Description>
      <DataType>
        <Basic>Real</Basic>
      </DataType>
    </Response>
    <Response>
      <Identifier>Outcome</Identifier>
      <DisplayName>Outcome</DisplayName>
      <Description>How the job ended: ok, out_of_tolerance, depleted, aborted or fault.</Description>
      <DataType>
        <Constrained>
          <DataType>
            <Basic>String</Basic>
          </DataType>
          <Constraints>
            <Set>
              <Value>ok</Value>
              <Value>out_of_tolerance</Value>
              <Value>depleted</Value>
              <Value>aborted</Value>
              <Value>fault</Value>
            </Set>
          </Constraints>
        </Constrained>
      </DataType>
    </Response>
    <Response>
      <Identifier>JobId</Identifier>
      <DisplayName>Job ID</DisplayName>
      <Description>The daemon's job id, for its HTTP API and results database.</Description>
      <DataType>
        <Basic>String</Basic>
      </DataType>
    </Response>
    <Response>
      <Identifier>Reason</Identifier>
      <DisplayName>Reason</DisplayName>
      <Description>Why the job ended as it did (empty for ok).</Description>
      <DataType>
        <Basic>String</Basic>
      </DataType>
    </Response>
    <IntermediateResponse>
      <Identifier>Stage</Identifier>
      <DisplayName>Stage</DisplayName>
      <Description>The job's current stage: 'queued', 'running' or the statechart state it entered (for example
        'execute_scoop' or 'execute_dispense').</Description>
      <DataType>
        <Basic>String</Basic>
      </DataType>
    </IntermediateResponse>
    <IntermediateResponse>
      <Identifier>CurrentMass</Identifier>
      <DisplayName>Current Mass</DisplayName>
      <Description>The latest balance reading in the vial, in milligrams.</Description>
      <DataType>
        <Basic>Real</Basic>
      </DataType>
    </IntermediateResponse>
    <DefinedExecutionErrors>
      <Identifier>UnknownMaterial</Identifier>
      <Identifier>ImpossibleTarget</Identifier>
      <Identifier>DaemonUnreachable</Identifier>
      <Identifier>JobNotFinished</Identifier>
    </DefinedExecutionErrors>
  </Command>
  <Command>
    <Identifier>Abort</Identifier>
    <DisplayName>Abort</DisplayName>
    <Description>Abort the running job: its activity is cancelled and the arm retreats to a safe pose. The job ends with
      the outcome 'aborted'.</Description>
    <Observable>No</Observable>
    <DefinedExecutionErrors>
      <Identifier>RequestRefused</Identifier>
      <Identifier>DaemonUnreachable</Identifier>
    </DefinedExecutionErrors>
  </Command>
  <Command>
    <Identifier>Hold</Identifier>
    <DisplayName>Hold</DisplayName>
    <Description>Hold the cell: no job starts until Resume. An idle cell holds at once; with a job running the hold
      takes effect once that job ends (a hold never interrupts motion).</Description>
    <Observable>No</Observable>
    <Parameter>
      <Identifier>Reason</Identifier>
      <DisplayName>Reason</DisplayName>
      <Description>Why the cell is held, shown in its state (may be empty).</Description>
      <DataType>
        <Constrained>
          <DataType>
            <Basic>String</Basic>
          </DataType>
          <Constraints>
            <MaximalLength>500</MaximalLength>
          </Constraints>
        </Constrained>
      </DataType>
    </Parameter>
    <DefinedExecutionErrors>
      <Identifier>RequestRefused</Identifier>
      <Identifier>DaemonUnreachable</Identifier>
    </DefinedExecutionErrors>
  </Command>
  <Command>
    <Identifier>Resume</Identifier>
    <DisplayName>Resume</DisplayName>
    <Description>Leave the held state (or cancel a pending hold) and carry on with the queue. Safe to repeat.</Description>
    <Observable>No</Observable>
    <DefinedExecutionErrors>
      <Identifier>DaemonUnreachable</Identifier>
    </DefinedExecutionErrors>
  </Command>
  <Property>
    <Identifier>CellState</Identifier>
    <DisplayName>Cell State</DisplayName>
    <Description>The cell's state as the daemon reports it now.</Description>
    <Observable>No</Observable>
    <DataType>
      <DataTypeIdentifier>CellStatus</DataTypeIdentifier>
    </DataType>
    <DefinedExecutionErrors>
      <Identifier>DaemonUnreachable</Identifier>
    </DefinedExecutionErrors>
  </Property>
  <Property>
    <Identifier>Materials</Identifier>
    <DisplayName>Materials</DisplayName>
    <Description>The names of the powders this cell can dose.</Description>
    <Observable>No</Observable>
    <DataType>
      <List>
        <DataType>
          <Basic>String</Basic>
        </DataType>
      </List>
    </DataType>
  </Property>
  <DefinedExecutionError>
    <Identifier>UnknownMaterial</Identifier>
    <DisplayName>Unknown Material</DisplayName>
    <Description>The cell does not know this powder. The Materials property lists the ones it knows.</Description>
  </DefinedExecutionError>
  <DefinedExecutionError>
    <Identifier>ImpossibleTarget</Identifier>
    <DisplayName>Impossible Target</DisplayName>
    <Description>The target mass is outside the range the cell's lab file accepts, or the tolerance is above the
      target. The message names the range.</Description>
  </DefinedExecutionError>
  <DefinedExecutionError>
    <Identifier>DaemonUnreachable</Identifier>
    <DisplayName>Daemon Unreachable</DisplayName>
    <Description>The SiLA server could not reach the cell's daemon, or lost it while a job ran. The message says
      which; a running job may still finish on the daemon.</Description>
  </DefinedExecutionError>
  <DefinedExecutionError>
    <Identifier>JobNotFinished</Identifier>
    <DisplayName>Job Not Finished</DisplayName>
    <Description>The job ended without a weighing result: it was cancelled while queued, or interrupted by a daemon
      crash.</Description>
  </DefinedExecutionError>
  <DefinedExecutionError>
    <Identifier>RequestRefused</Identifier>
    <DisplayName>Request Refused</DisplayName>
    <Description>The cell refused the request in its current state (for example Abort with no job running).</Description>
  </DefinedExecutionError>
  <DataTypeDefinition>
    <Identifier>CellStatus</Identifier>
    <DisplayName>Cell Status</DisplayName>
    <Description>What the cell is doing.</Description>
    <DataType>
      <Structure>
        <Element>
          <Identifier>State</Identifier>
          <DisplayName>State</DisplayName>
          <Description>The statechart state (for example 'idle', 'held' or 'execute_dispense').</Description>
          <DataType>
            <Basic>String</Basic>
          </DataType>
        </Element>
        <Element>
          <Identifier>Held</Identifier>
          <DisplayName>Held</DisplayName>
          <Description>Whether the cell is held (no job starts until Resume).</Description>
          <DataType>
            <Basic>Boolean</Basic>
          </DataType>
        </Element>
        <Element>
          <Identifier>HeldReason</Identifier>
          <DisplayName>Held Reason</DisplayName>
          <Description>Why the cell is held (empty if it is not).</Description>
          <DataType>
            <Basic>String</Basic>
          </DataType>
        </Element>
        <Element>
          <Identifier>HoldPending</Identifier>
          <DisplayName>Hold Pending</DisplayName>
          <Description>Whether a hold was asked for while a job runs: the cell holds when that job ends (a hold
            never interrupts motion).</Description>
          <DataType>
            <Basic>Boolean</Basic>
          </DataType>
        </Element>
        <Element>
          <Identifier>CurrentJob</Identifier>
          <DisplayName>Current Job</DisplayName>
          <Description>The running job's id (empty if none).</Description>
          <DataType>
            <Basic>String</Basic>
          </DataType>
        </Element>
        <Element>
          <Identifier>QueuedJobs</Identifier>
          <DisplayName>Queued Jobs</DisplayName>
          <Description>How many jobs wait in the queue.</Description>
          <DataType>
            <Basic>Integer</Basic>
          </DataType>
        </Element>
      </Structure>
    </DataType>
  </DataTypeDefinition>
</Feature>
